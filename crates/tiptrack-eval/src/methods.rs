//! A recording → a tip track (time, position, 3×3 covariance) per method, at a fixed output rate on
//! the reference clock, causal: the output at t uses only what has arrived by t (arrival ≤ t).
//!
//! - `em_raw`: the latest EM2 tip as measured (registered, no correction), covariance R of the EM noise.
//! - `optical_rigid`: the latest optical tip through the rigid model, held while occluded; the
//!   covariance is the optical noise of that sample, *also held* (it does not grow during an
//!   occlusion: this is what a naive system claims, and the NEES shows what it costs).
//! - `fused`, `fused_independent`, `fused_ci`: one local tracker per tip sensor (measurements.rs),
//!   the fusion center with exact cross-covariances (the patent's Eq. 5), fused with
//!   `Method::Optimal`, `Independent` and covariance intersection (trace).
//! - `centralized`: one filter over every raw tip measurement, late ones placed exactly.
//!
//! All Kalman methods share one constant-velocity model (continuous white-noise acceleration, q).

use tiptrack_core::fusion::{CentralizedConfig, CentralizedFilter, CiCriterion, FusionCenter, FusionCenterConfig, Method, Pipeline};
use tiptrack_core::local_tracker::{LocalTracker, LocalTrackerConfig};
use tiptrack_core::models::ConstantVelocity;
use tiptrack_core::{Clock, Matrix, Nanos};
use tiptrack_sim::scenario::MotionModel;
use tiptrack_sim::Recording;

use crate::error::EvalError;
use crate::measurements::{self as m, ClockSource, TipSensorKind, TipSensors};
use crate::track::{FoundClock, SensorNis, TipTrack};

/// Process noise for the instrument scenarios, mm²/s³ per axis. The hand-guided tip follows
/// minimum-jerk moves, not a white-noise acceleration; on `nominal` (seed 1, 1 run) q = 1e3 gave
/// the lowest fused RMSE of {1e3, 3e3, 1e4, 3e4, 2e5} and a position ANEES of 3.2 (consistent).
pub const INSTRUMENT_Q_MM2_S3: f64 = 1.0e3;

/// Prior variance of the velocity at initialisation, (mm/s)².
pub const INIT_VELOCITY_VAR: f64 = 1.0e4;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum MethodName {
    EmRaw,
    OpticalRigid,
    Fused,
    FusedIndependent,
    FusedCi,
    Centralized,
}

impl MethodName {
    pub const ALL: [MethodName; 6] =
        [MethodName::EmRaw, MethodName::OpticalRigid, MethodName::Fused, MethodName::FusedIndependent, MethodName::FusedCi, MethodName::Centralized];

    pub fn name(self) -> &'static str {
        match self {
            MethodName::EmRaw => "em_raw",
            MethodName::OpticalRigid => "optical_rigid",
            MethodName::Fused => "fused",
            MethodName::FusedIndependent => "fused_independent",
            MethodName::FusedCi => "fused_ci",
            MethodName::Centralized => "centralized",
        }
    }

    pub fn parse(name: &str) -> Result<MethodName, EvalError> {
        Self::ALL.into_iter().find(|m| m.name() == name).ok_or_else(|| EvalError::UnknownMethod {
            name: name.into(),
            known: Self::ALL.map(MethodName::name).join(", "),
        })
    }

    fn fusion(self) -> Option<Method> {
        match self {
            MethodName::Fused => Some(Method::Optimal),
            MethodName::FusedIndependent => Some(Method::Independent),
            MethodName::FusedCi => Some(Method::CovarianceIntersection(CiCriterion::Trace)),
            _ => None,
        }
    }

    /// Whether `rec` has what this method needs; the error names the missing device or frame.
    pub fn check(self, rec: &Recording) -> Result<(), EvalError> {
        let h = &rec.header;
        let have_devices = || h.devices.iter().map(|d| d.device.as_str()).collect::<Vec<_>>().join(", ");
        let have_frames = || h.frames.keys().map(String::as_str).collect::<Vec<_>>().join(", ");
        let device = |d: &str| {
            if h.devices.iter().any(|x| x.device == d) {
                Ok(())
            } else {
                Err(EvalError::MissingDevice { method: self.name().into(), device: d.into(), have: have_devices() })
            }
        };
        let frame = |f: &str| {
            if h.frames.contains_key(f) {
                Ok(())
            } else {
                Err(EvalError::MissingFrame { method: self.name().into(), frame: f.into(), have: have_frames() })
            }
        };
        match self {
            MethodName::EmRaw => device(m::EM2).and(frame(m::EM_TO_REFERENCE)),
            MethodName::OpticalRigid => device(m::STYLUS).and(frame(m::TIP_TO_STYLUS)),
            _ => {
                if TipSensors::from_recording(&Recording { header: h.clone(), samples: vec![], truth: vec![] }, &ClockSource::Reference).sensors.is_empty() {
                    Err(EvalError::NoTipSensor { method: self.name().into(), have: have_devices() })
                } else {
                    Ok(())
                }
            }
        }
    }

    /// The methods `rec` has what they need for, in `ALL` order.
    pub fn applicable(rec: &Recording) -> Vec<MethodName> {
        Self::ALL.into_iter().filter(|m| m.check(rec).is_ok()).collect()
    }
}

/// How to run the methods.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// Output rate on the reference clock.
    pub rate_hz: f64,
    /// Process noise of the CV model. `None`: the true q of a point scenario, else
    /// `INSTRUMENT_Q_MM2_S3`.
    pub q_mm2_s3: Option<f64>,
    pub clocks: ClockSource,
}

impl Default for Options {
    fn default() -> Self {
        Options { rate_hz: 50.0, q_mm2_s3: None, clocks: ClockSource::Truth }
    }
}

impl Options {
    pub fn q_for(&self, rec: &Recording) -> f64 {
        let sc = &rec.header.scenario;
        self.q_mm2_s3.unwrap_or(if sc.motion.model == MotionModel::Point { sc.point.q_mm2_s3 } else { INSTRUMENT_Q_MM2_S3 })
    }

    pub fn period_ns(&self) -> Result<Nanos, EvalError> {
        if !(self.rate_hz > 0.0 && self.rate_hz <= 1e6) {
            return Err(EvalError::BadOption { name: "rate_hz", value: self.rate_hz.to_string(), why: "must be in (0, 1e6] Hz" });
        }
        Ok((1e9 / self.rate_hz).round() as Nanos)
    }

    fn check(&self) -> Result<(), EvalError> {
        self.period_ns()?;
        if let Some(q) = self.q_mm2_s3 {
            if !(q > 0.0 && q.is_finite()) {
                return Err(EvalError::BadOption { name: "q_mm2_s3", value: q.to_string(), why: "must be > 0" });
            }
        }
        Ok(())
    }
}

/// The reorder window and future tolerance that cover every measurement of `sensors` (buffer
/// sizing only: a window that is too short would refuse late data, and it is counted).
pub fn windows(sensors: &TipSensors) -> (Nanos, Nanos) {
    let ms = 1_000_000;
    let age = sensors.measurements.iter().map(|x| x.arrival_ns - x.t_ns).max().unwrap_or(0);
    let ahead = sensors.measurements.iter().map(|x| x.t_ns - x.arrival_ns).max().unwrap_or(0);
    ((age + 20 * ms).max(50 * ms), ahead.max(0) + ms)
}

/// Runs `methods` over `rec`. All share one pass over the measurements; each output time sees
/// exactly the measurements that arrived by then.
pub fn run(rec: &Recording, methods: &[MethodName], opts: &Options) -> Result<Vec<TipTrack>, EvalError> {
    opts.check()?;
    for mth in methods {
        mth.check(rec)?;
    }
    let period = opts.period_ns()?;
    let q = opts.q_for(rec);
    let sensors = TipSensors::from_recording(rec, &opts.clocks);
    let n = sensors.sensors.len();
    let (window_ns, future_tolerance_ns) = windows(&sensors);

    let needs_center = methods.iter().any(|m| m.fusion().is_some());
    let needs_central = methods.contains(&MethodName::Centralized);
    let mut pipeline = if needs_center || needs_central {
        let trackers = sensors
            .sensors
            .iter()
            .map(|s| {
                // Measurements come on the reference clock already (TipMeasurement::t_ns).
                let cfg = LocalTrackerConfig {
                    sensor: s.name.clone(),
                    clock: Clock::REFERENCE,
                    r: Matrix::<3, 3>::identity(),
                    init_derivative_var: [INIT_VELOCITY_VAR; 2],
                };
                LocalTracker::new(cfg, Box::new(ConstantVelocity::new(q)))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let center = FusionCenter::new(FusionCenterConfig { sensors: n, window_ns, future_tolerance_ns }, Box::new(ConstantVelocity::new(q)))?;
        let central = if needs_central {
            let cfg = CentralizedConfig { sensors: n, window_ns, future_tolerance_ns, init_derivative_var: [INIT_VELOCITY_VAR; 2] };
            Some(CentralizedFilter::new(cfg, Box::new(ConstantVelocity::new(q)))?)
        } else {
            None
        };
        Some(Pipeline::new(trackers, center, central))
    } else {
        None
    };

    let sc = &rec.header;
    let mut tracks: Vec<TipTrack> = methods
        .iter()
        .map(|mth| TipTrack::new(mth.name(), &sc.scenario.name, sc.seed, opts.rate_hz, q, opts.clocks.name()))
        .collect();
    let em = sensors.index(TipSensorKind::Em);
    let optical = sensors.index(TipSensorKind::Optical);
    let mut latest: Vec<Option<usize>> = vec![None; n];
    let mut nis_sum = vec![0.0; n];
    let mut nis_count = vec![0u64; n];
    let mut refused = 0u64;

    let ms = &sensors.measurements;
    let end = rec.samples.last().map_or(0, |s| s.t_arrival_ns);
    let mut next = 0;
    let mut t = period;
    while t <= end {
        while let Some(x) = ms.get(next).filter(|x| x.arrival_ns <= t) {
            latest[x.sensor] = Some(next);
            if let Some(p) = pipeline.as_mut() {
                match p.trackers[x.sensor].update(x.t_ns, &x.z, Some(&x.r)) {
                    Ok(track) => {
                        if let Some(u) = &track.update {
                            nis_sum[x.sensor] += u.nis;
                            nis_count[x.sensor] += 1;
                        }
                        if let Some(c) = p.centralized.as_mut() {
                            // A refusal is counted inside the filter.
                            let _ = c.on_measurement(x.sensor, track.t_ns, &x.z, &x.r, x.arrival_ns);
                        }
                        if needs_center {
                            // Likewise counted inside the center.
                            let _ = p.center.on_track(x.sensor, &track, x.arrival_ns);
                        }
                    }
                    Err(_) => refused += 1,
                }
            }
            next += 1;
        }
        for (mth, out) in methods.iter().zip(tracks.iter_mut()) {
            let held = |s: Option<usize>| s.and_then(|s| latest[s]).map(|k| (ms[k].z, ms[k].r));
            let est = match mth {
                MethodName::EmRaw => held(em),
                MethodName::OpticalRigid => held(optical),
                MethodName::Centralized => {
                    let c = pipeline.as_ref().and_then(|p| p.centralized.as_ref()).expect("built when asked for");
                    c.estimate(t).ok().map(|g| (g.x.fixed_rows::<3>(0).into_owned(), g.p.fixed_view::<3, 3>(0, 0).into_owned()))
                }
                fused => {
                    let p = pipeline.as_mut().expect("built when asked for");
                    let f = p.center.fuse_with(t, fused.fusion().expect("a fusion method"));
                    f.ok().map(|f| (f.x.fixed_rows::<3>(0).into_owned(), f.p.fixed_view::<3, 3>(0, 0).into_owned()))
                }
            };
            if let Some((x, p)) = est {
                out.push(t, &x, &p);
            }
        }
        t += period;
    }

    let nis: Vec<SensorNis> = sensors
        .sensors
        .iter()
        .enumerate()
        .filter(|(i, _)| nis_count[*i] > 0)
        .map(|(i, s)| SensorNis { sensor: s.name.clone(), count: nis_count[i], mean: nis_sum[i] / nis_count[i] as f64 })
        .collect();
    let (center_rejected, central_rejected) = pipeline.as_ref().map_or((0, 0), |p| {
        (p.center.rejections().total(), p.centralized.as_ref().map_or(0, |c| c.rejections().total() + c.filter_failures()))
    });
    for (mth, out) in methods.iter().zip(tracks.iter_mut()) {
        match mth {
            MethodName::Centralized => out.rejected = refused + central_rejected + sensors.clock_refused,
            m if m.fusion().is_some() => {
                out.rejected = refused + center_rejected + sensors.clock_refused;
                out.nis = nis.clone();
                let reference = sensors.clock_reference.as_deref().unwrap_or_default();
                out.clocks_found = sensors.clocks_found.iter().map(|(n, e)| FoundClock::new(n, reference, e)).collect();
                out.clock_held = sensors.clock_held;
            }
            _ => {}
        }
        out.dropped_us = sensors.us_without_probe_pose;
    }
    Ok(tracks)
}
