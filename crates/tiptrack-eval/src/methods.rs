//! A recording → a tip track (time, position, 3×3 covariance) per method, at a fixed output rate
//! on the reference clock, causal: the output at t uses only what has arrived by t.
//!
//! Recording → estimator → tracks: the session is split into the estimator's view (view.rs: a
//! configuration and the samples as the wire delivers them) and the truth, and the view goes
//! through tiptrack_estimator::Estimator — the code `tiptrack serve` runs — fed and ticked
//! exactly as `serve --replay` feeds and ticks it (same times, same epoch), so the two give the
//! same tip at the same output times, bit for bit. Methods are the estimator's
//! (tiptrack_estimator::method); one pass serves every method asked for.

use tiptrack_core::{Matrix, Nanos, Vector};
use tiptrack_estimator::{ClockStatus, EmCorrectionStatus, Estimator, EstimatorConfig};
pub use tiptrack_estimator::Method as MethodName;
use tiptrack_sim::Recording;

use crate::error::EvalError;
use crate::track::{FoundClock, SensorNis, TipTrack};
use crate::view;

/// The methods an evaluation compares (`interim` is the service's comparison, not the report's).
pub const EVALUATED: [MethodName; 9] = [
    MethodName::EmRaw,
    MethodName::OpticalRigid,
    MethodName::Fused,
    MethodName::FusedIndependent,
    MethodName::FusedCi,
    MethodName::Centralized,
    MethodName::Patent,
    MethodName::Tiptrack,
    MethodName::AcousticOnly,
];

/// 2023-11-14T22:13:20Z: recording time 0 as a wall-clock stamp (OpenIGTLink reads a zero
/// timestamp as "unset"); the replay of a recording through the service runs on this scale.
pub const REPLAY_EPOCH_NS: i64 = 1_700_000_000_000_000_000;

/// How sensor timestamps are mapped to the reference clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ClockSource {
    /// As configured: by default found live from the data (the optical tracker is the reference).
    #[default]
    Online,
    /// Yardstick: each sensor's true clock (reads the truth).
    Truth,
    /// Sensor timestamps taken as reference time (what ignoring the clocks costs).
    Reference,
}

impl ClockSource {
    pub fn name(&self) -> &'static str {
        match self {
            ClockSource::Truth => "truth",
            ClockSource::Reference => "reference",
            ClockSource::Online => "online",
        }
    }

    pub fn parse(name: &str) -> Result<ClockSource, EvalError> {
        match name {
            "online" => Ok(ClockSource::Online),
            "truth" => Ok(ClockSource::Truth),
            "reference" => Ok(ClockSource::Reference),
            _ => Err(EvalError::BadOption { name: "clocks", value: name.into(), why: "must be online, truth or reference" }),
        }
    }
}

/// How to run the methods.
#[derive(Debug, Clone, PartialEq)]
pub struct Options {
    /// Output rate on the reference clock.
    pub rate_hz: f64,
    /// Process noise of the CV model; `None`: the configuration's.
    pub q_mm2_s3: Option<f64>,
    /// Hold q at that value instead of finding it online (motion_noise.rs): what a fixed q costs.
    pub fixed_q: bool,
    /// Keep the datasheet's noise figures instead of each sensor's jitter found online
    /// (noise_jitter.rs): what the online noise gains.
    pub datasheet_noise: bool,
    pub clocks: ClockSource,
    /// The estimator's configuration; `None`: the one a user would have for the recording
    /// (view::config_for: datasheet figures, clocks found online).
    pub config: Option<EstimatorConfig>,
    /// A point-target scenario's exact model instead (view::matched_config: its q, its sensors'
    /// noise, no gate): the yardstick for the filter's own consistency, named, never the default.
    pub matched: bool,
    /// The session as a rigid tool with one EM coil (view::rigid): what most real recordings are.
    pub rigid: bool,
}

impl Default for Options {
    fn default() -> Self {
        Options { rate_hz: 50.0, q_mm2_s3: None, fixed_q: false, datasheet_noise: false, clocks: ClockSource::Online, config: None, matched: false, rigid: false }
    }
}

impl Options {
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

    /// The estimator's configuration for `rec` under these options.
    pub fn config_for(&self, rec: &Recording) -> EstimatorConfig {
        let mut c = match &self.config {
            Some(c) => c.clone(),
            None if self.matched => view::matched_config(view::config_for(rec), rec),
            None => view::config_for(rec),
        };
        if self.rigid {
            c = view::rigid(c, rec);
        }
        c = match self.clocks {
            ClockSource::Online => c,
            ClockSource::Truth => view::with_true_clocks(c, rec),
            ClockSource::Reference => view::with_reference_clocks(c),
        };
        if let Some(q) = self.q_mm2_s3 {
            c.process_noise = q;
        }
        if self.fixed_q {
            c.adaptive_process_noise = false;
        }
        if self.datasheet_noise {
            c.online_noise = false;
        }
        c
    }
}

/// Whether `rec` has what `method` needs; the error names the missing device or frame.
pub fn check(method: MethodName, rec: &Recording) -> Result<(), EvalError> {
    let h = &rec.header;
    let have_devices = || h.devices.iter().map(|d| d.device.as_str()).collect::<Vec<_>>().join(", ");
    let have_frames = || h.frames.keys().map(String::as_str).collect::<Vec<_>>().join(", ");
    let name = || method.name().to_string();
    let device = |d: &str| {
        if h.devices.iter().any(|x| x.device == d) {
            Ok(())
        } else {
            Err(EvalError::MissingDevice { method: name(), device: d.into(), have: have_devices() })
        }
    };
    let frame = |f: &str| {
        if h.frames.contains_key(f) {
            Ok(())
        } else {
            Err(EvalError::MissingFrame { method: name(), frame: f.into(), have: have_frames() })
        }
    };
    match method {
        MethodName::EmRaw => device(view::EM2).and(frame("EmTrackerToReference")),
        MethodName::OpticalRigid => device(view::STYLUS).and(frame("TipToStylus")),
        // The shaft coil nearest the tip, its calibration and the optical tool that predicts it.
        MethodName::Patent | MethodName::Tiptrack => device(view::STYLUS)
            .and(frame("TipToStylus"))
            .and(device(view::EM2))
            .and(frame("EmTrackerToReference"))
            .and(device(view::EM1).and(frame("EM1ToStylus")).or_else(|_| device(view::EM0).and(frame("EM0ToStylus")))),
        // A device whose beacons cannot fix the tip is left out of the configuration (view.rs).
        MethodName::AcousticOnly if !view::config_for(rec).sensors.iter().any(|s| s.kind == tiptrack_estimator::SensorKind::Acoustic) => Err(EvalError::MissingDevice {
            method: name(),
            device: "an acoustic range device (<Name>Ranges) with 4 beacons not in one plane".into(),
            have: have_devices(),
        }),
        _ if view::config_for(rec).sensors.is_empty() => Err(EvalError::NoTipSensor { method: name(), have: have_devices() }),
        _ => Ok(()),
    }
}

/// The methods `rec` has what they need for, in `EVALUATED` order.
pub fn applicable(rec: &Recording) -> Vec<MethodName> {
    EVALUATED.into_iter().filter(|m| check(*m, rec).is_ok()).collect()
}

/// One tip measurement the estimator formed (reference clock, recording time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TipMeasurement {
    pub sensor: usize,
    pub t_ns: Nanos,
    pub arrival_ns: Nanos,
    pub z: Vector<3>,
    pub r: Matrix<3, 3>,
}

/// Every tip measurement the estimator made of a recording, in arrival order (for the PCRLB).
#[derive(Debug, Clone)]
pub struct TipSensors {
    pub sensors: Vec<String>,
    pub measurements: Vec<TipMeasurement>,
}

/// The estimator after a recording, and what it gave.
struct Pass {
    tracks: Vec<TipTrack>,
    estimator: Estimator,
}

fn pass(rec: &Recording, methods: &[MethodName], opts: &Options, keep_measurements: bool) -> Result<Pass, EvalError> {
    opts.check()?;
    if opts.config.is_none() {
        for m in methods {
            check(*m, rec)?;
        }
    }
    let period = opts.period_ns()?;
    let mut config = opts.config_for(rec);
    // The configured method is run too: make it one of those asked for (no second correction).
    if let Some(m) = methods.first() {
        config.method = *m;
    }
    let mut est = Estimator::for_methods(&config, methods)?;
    if keep_measurements {
        est.keep_measurements();
    }
    let h = &rec.header;
    let mut tracks: Vec<TipTrack> =
        methods.iter().map(|m| TipTrack::new(m.name(), &h.scenario.name, h.seed, opts.rate_hz, config.process_noise, opts.clocks.name())).collect();
    let inputs = view::inputs(rec, &config);
    // The output grid of `serve --replay`: multiples of the period on the epoch's scale; ticks
    // due before an arrival go first (a sample arriving at a tick is used by it).
    let epoch = REPLAY_EPOCH_NS;
    let first = inputs.first().map_or(0, |i| i.t_arrival_ns);
    let mut next_tick = (epoch + first).div_euclid(period) * period + period;
    for x in &inputs {
        let arrival = epoch + x.t_arrival_ns;
        while next_tick < arrival {
            for (m, out) in methods.iter().zip(tracks.iter_mut()) {
                if let Some(f) = est.output_as(next_tick, *m) {
                    let p = &f.tip_to_reference;
                    out.push(next_tick - epoch, &Vector::<3>::new(p[0][3], p[1][3], p[2][3]), &Matrix::<3, 3>::from_fn(|i, j| f.position_cov[i][j]));
                    out.set_heading([p[0][2], p[1][2], p[2][2]], f.heading_cov, f.rotation_cov);
                }
            }
            next_tick += period;
        }
        est.on_sample(x.sensor, epoch + x.t_sensor_ns, arrival, &x.sample);
    }
    est.idle();

    let status = est.status();
    let clocks = est.clocks();
    let nis: Vec<SensorNis> = status
        .iter()
        .filter(|s| s.nis_count > 0)
        .map(|s| SensorNis { sensor: s.sensor.clone(), count: s.nis_count, mean: s.nis_sum / s.nis_count as f64 })
        .collect();
    let rejected: u64 = status.iter().map(|s| s.rejected).sum::<u64>() + est.clock_refused();
    let reference = clocks.iter().find_map(|c| c.reference.clone()).unwrap_or_default();
    let found: Vec<FoundClock> = status
        .iter()
        .zip(&clocks)
        .filter(|(_, c)| c.source == "online")
        .map(|(s, c)| found_clock(&s.sensor, &reference, c))
        .collect();
    let held: u64 = clocks.iter().filter_map(|c| c.held).sum();
    let dropped_us: u64 = status.iter().map(|s| s.without_probe_pose).sum();
    let corrections = est.em_corrections();
    for (m, out) in methods.iter().zip(tracks.iter_mut()) {
        out.dropped_us = dropped_us;
        match m {
            MethodName::Centralized => out.rejected = rejected + est.centralized_rejected(),
            m if m.corrects_em() => {
                // The gates' rejections (shaft coil, tip coil) are the method's too.
                let gated: u64 =
                    corrections.iter().filter(|c| c.method == m.name()).map(|c| c.coil_gate.rejected() + c.tip_gate.rejected()).sum();
                out.rejected = rejected + gated;
                out.nis = nis.clone();
                out.clocks_found = found.clone();
                out.clock_held = held;
            }
            m if m.fusion().is_some() || *m == MethodName::Interim => {
                out.rejected = rejected;
                out.nis = nis.clone();
                out.clocks_found = found.clone();
                out.clock_held = held;
            }
            _ => {}
        }
    }
    Ok(Pass { tracks, estimator: est })
}

fn found_clock(sensor: &str, reference: &str, c: &ClockStatus) -> FoundClock {
    FoundClock {
        sensor: sensor.into(),
        reference: reference.into(),
        epoch_ns: c.at_ns.map_or(0, |t| t - REPLAY_EPOCH_NS),
        offset_ms: c.offset_ms,
        offset_sd_ms: c.offset_sd_ms.unwrap_or(0.0),
        drift_ppm: c.drift_ppm.unwrap_or(0.0),
        drift_sd_ppm: c.drift_sd_ppm.unwrap_or(0.0),
        converged: c.converged.unwrap_or(false),
        motion_s: c.motion_s.unwrap_or(0.0),
        converged_after_motion_s: c.converged_after_motion_s,
        bias_mm: c.bias_mm.unwrap_or_default(),
    }
}

/// Runs `methods` over `rec` in one pass of the one estimator.
pub fn run(rec: &Recording, methods: &[MethodName], opts: &Options) -> Result<Vec<TipTrack>, EvalError> {
    Ok(pass(rec, methods, opts, false)?.tracks)
}

/// Runs `methods` over `rec` and returns, with the tracks, what each EM-correcting method among
/// them knew at the end (bias, covariances, gates, changes).
pub fn run_with_corrections(rec: &Recording, methods: &[MethodName], opts: &Options) -> Result<(Vec<TipTrack>, Vec<EmCorrectionStatus>), EvalError> {
    let p = pass(rec, methods, opts, false)?;
    Ok((p.tracks, p.estimator.em_corrections()))
}

/// The tip measurements the estimator made of `rec` (times on the recording's scale).
pub fn measurements(rec: &Recording, opts: &Options) -> Result<TipSensors, EvalError> {
    let config = opts.config_for(rec);
    let p = pass(rec, &[MethodName::Fused], &Options { config: Some(config.clone()), clocks: ClockSource::Online, ..opts.clone() }, true)?;
    let measurements = p
        .estimator
        .measurements()
        .iter()
        .map(|m| TipMeasurement {
            sensor: m.sensor,
            t_ns: m.t_ns - REPLAY_EPOCH_NS,
            arrival_ns: m.arrival_ns - REPLAY_EPOCH_NS,
            z: Vector::<3>::from(m.z),
            r: Matrix::<3, 3>::from_fn(|i, j| m.r[i][j]),
        })
        .collect();
    Ok(TipSensors { sensors: config.sensors.iter().map(|s| s.name.clone()).collect(), measurements })
}
