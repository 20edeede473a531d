//! The one estimator: sensor samples in arrival order → the tip at any output time, and what it
//! knows about each sensor. `tiptrack serve` (through its transport) and `tiptrack replay` /
//! `montecarlo` (through a recording) drive this code and nothing else.
//!
//! Data flows one way: sample → measurement (geometry.rs, probe.rs) → reference clock
//! (clocks.rs) → local tracker → fusion center / centralized filter → output (method.rs).
//! Deterministic: the outputs are a function of the calls in order (no clocks, no randomness),
//! so a replay repeats the live outputs bit for bit.
//!
//! Each valid sample becomes a tip measurement in Reference with its covariance, placed on the
//! reference clock by its sensor's clock (configured, or found online with the timing
//! uncertainty added to its covariance); its sensor's local tracker (constant velocity, the
//! configured process noise) updates, and the local track reaches the fusion center at the
//! sample's arrival time. A sample that has not arrived by an output time is not used; a late
//! one (within the reorder window = the largest `latency_max_ms`) is put in its place.
//!
//! A track the center refuses is counted per sensor and reason. If it was a sensor's first
//! track, that sensor's tracker is restarted so its next sample initialises it again.
//!
//! Orientation is not estimated yet: the output borrows the rotation of the freshest valid pose
//! among the live sensors.

use nalgebra::{Matrix3, Vector3};
use tiptrack_core::fusion::{CentralizedConfig, CentralizedFilter, FusionCenter, FusionCenterConfig, Rejection, Rejections};
use tiptrack_core::local_tracker::{GateConfig, LocalTrack, LocalTracker, LocalTrackerConfig, TrackerRejections};
use tiptrack_core::range_tracker::RangeTracker;
use std::sync::Arc;

use tiptrack_core::models::{QSchedule, ScheduledVelocity};
use tiptrack_core::{Matrix, TrackerError, Vector};

use crate::clocks::{ClockStatus, Placement, SensorClocks};
pub use crate::config::INIT_VELOCITY_VAR;
use crate::config::{EstimatorConfig, Mat4, ReferenceLost, SensorKind, INIT_ACCELERATION_VAR};
use crate::disagreement::Disagreement;
use crate::em_correction::{EmCorrection, EmCorrectionStatus, Noise, SELF_COIL};
use crate::error::EstimatorError;
use crate::geometry::Geometry;
use crate::noise_jitter::SensorJitter;
use crate::method::Method;
use crate::motion_noise::MotionNoise;
use crate::orientation::{OrientationStatus, SourceId, ToolOrientation};
use crate::probe::Probe;
use crate::reference::TrackedReference;
use crate::sample::{CenterRejections, CenterSequence, FusedTip, Measurement, Sample, SensorStatus, TrackerCounts};


struct SensorState {
    kind: SensorKind,
    gate: GateConfig,
    tracker: LocalTracker<6>,
    tracker_config: LocalTrackerConfig,
    geometry: Geometry,
    /// Its white noise measured from its own poses (the figures not configured), noise_jitter.rs.
    jitter: Option<SensorJitter>,
    /// σ² per axis of its tip calibration (a bias of the session: added at the output it anchors).
    calibration_var: f64,
    stale_ns: i64,
    /// Tool orientation in Reference from the last valid pose (the raw methods give it).
    rotation: Matrix3<f64>,
    /// EM coil degrees of freedom (5: its z only), and its shaft coils'.
    dof: u8,
    shaft_dofs: Vec<u8>,
    /// Poses whose rotation is none (|R'R − I| beyond tolerance, a reflection, non-finite).
    not_a_rotation: u64,
    last_valid_arrival_ns: Option<i64>,
    /// The latest measurement as made (the raw methods hold it).
    latest: Option<(Vector3<f64>, Matrix<3, 3>)>,
    /// The center holds an initialising track of this sensor.
    in_center: bool,
    updates: u64,
    /// Refused by the local tracker (time going backwards, non-finite).
    tracker_rejected: u64,
    /// The by-reason counts of trackers this sensor had before its current one.
    retired: TrackerRejections,
    duplicates: u64,
    without_probe_pose: u64,
    /// Ultrasound detections no live tracker puts the tip near (clutter, a bright reflector).
    clutter: u64,
    /// Follows the tracked reference: its tracker's map to the reference's tracker (identity for
    /// the reference's own tracker); its poses are mapped to Reference before anything else.
    follows: Option<Mat4>,
    without_reference: u64,
    nis_sum: f64,
    nis_count: u64,
    center_rejected: Rejections,
    central_rejected: u64,
    /// The shaft coil (index into `shaft_coils`) that is also this sensor's `clock_via`.
    via_coil: Option<usize>,
    /// An acoustic sensor's range-only tracker (its `tracker` is then unused).
    ranges: Option<RangeTracker>,
    /// σ per axis of an acoustic sensor's beacon registration (a bias of the session).
    beacon_sd: f64,
}

impl SensorState {
    /// A local tracker's track, or its refusal counted (a duplicate apart).
    fn counted(&mut self, update: Result<LocalTrack<6>, TrackerError>) -> Option<LocalTrack<6>> {
        match update {
            Ok(track) => Some(track),
            Err(TrackerError::DuplicateTimestamp { .. }) => {
                self.duplicates += 1;
                None
            }
            Err(_) => {
                self.tracker_rejected += 1;
                None
            }
        }
    }
}

pub struct Estimator {
    method: Method,
    sensors: Vec<SensorState>,
    names: Vec<String>,
    probes: Vec<Option<Probe>>,
    /// `None` when no method asked for needs it (or without sensors).
    center: Option<FusionCenter<6>>,
    central: Option<CentralizedFilter<6>>,
    clocks: SensorClocks,
    /// The online q and the schedule every filter here shares (motion_noise.rs).
    motion: MotionNoise,
    future_tolerance_ns: i64,
    log: Option<Vec<Measurement>>,
    /// The EM-correcting methods asked for (`patent`, `tiptrack`), each with its corrected EM track
    /// and its own fusion center.
    corrections: Vec<EmCorrection>,
    reference: Option<TrackedReference>,
    on_reference_lost: ReferenceLost,
    /// The sensors' tips compared pairwise (disagreement.rs); `direct[i]`: by sensor i's own
    /// measurements (not a tip coil on a flexible segment: it is compared by its shaft coil's
    /// bias against the optical instead), and the coil frames seen.
    disagreement: Disagreement,
    direct: Vec<bool>,
    coil_frames_seen: u64,
    /// The latest arrival seen (status messages say whether the reference is lost by it).
    last_arrival_ns: Option<i64>,
    /// The instrument's orientation, filtered (orientation.rs): the optical tool's frame, else the
    /// first EM sensor's.
    orientation: Option<ToolOrientation>,
}

/// TipToReference from an orientation and a position.
fn tip_matrix(rotation: &Matrix3<f64>, x: &Vector<6>) -> Mat4 {
    crate::geometry::mat4(rotation, &Vector3::new(x[0], x[1], x[2]))
}

/// The smallest rotation taking the direction `from` onto `to` (identity when they are opposite,
/// which a bend of under half a turn never makes them).
fn turn_onto(from: &Vector3<f64>, to: &Vector3<f64>) -> Matrix3<f64> {
    nalgebra::Rotation3::rotation_between(from, to).map_or_else(Matrix3::identity, |r| r.into_inner())
}

fn block3<const N: usize>(p: &Matrix<N, N>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| p[(i, j)]))
}

impl Estimator {
    /// The estimator of `config` with its configured method.
    pub fn new(config: &EstimatorConfig) -> Result<Self, EstimatorError> {
        Self::for_methods(config, &[config.method])
    }

    /// One estimator that can give the output of each of `methods` (`output_as`) from one pass
    /// over the samples; `output` gives the configured method's.
    pub fn for_methods(config: &EstimatorConfig, methods: &[Method]) -> Result<Self, EstimatorError> {
        config.validate()?;
        for m in methods {
            config.check_method(*m)?;
        }
        // A follower's poses reach everything below already in Reference (reference.rs).
        let follows: Vec<Option<Mat4>> = (0..config.sensors.len()).map(|i| config.follows_reference(i).then_some(config.sensors[i].to_reference)).collect();
        let reference = config.reference_index().map(|r| TrackedReference::new(r, &config.sensors[r]));
        let mut mapped = config.clone();
        for (s, f) in mapped.sensors.iter_mut().zip(&follows) {
            if f.is_some() {
                s.to_reference = crate::config::IDENTITY;
            }
        }
        let config = &mapped;
        // Scored: the sensors that see the tip (their banks restart after the trackers' stale gap).
        // The acoustic's ranges are not scored (not a position): without a scored sensor, q is the
        // configured one (an unscored bank would sit at its grid's middle, 10× it).
        let scored: Vec<Option<i64>> = config.sensors.iter().map(|s| (!matches!(s.kind, SensorKind::Force | SensorKind::Reference | SensorKind::Acoustic)).then(|| s.stale_timeout_ns())).collect();
        let adaptive = config.adaptive_process_noise && scored.iter().any(Option::is_some);
        let motion = MotionNoise::new(config.process_noise, adaptive, &scored);
        let schedule = motion.schedule().clone();
        let model = || Box::new(ScheduledVelocity::new(schedule.clone(), 0.0));
        let model_error = |e: TrackerError| EstimatorError::config("sensors", e.to_string());
        let sensors = config
            .sensors
            .iter()
            .map(|s| {
                let tracker_config = s.tracker_config();
                Ok(SensorState {
                    kind: s.kind,
                    gate: config.gate_for(s),
                    tracker: LocalTracker::with_gate(tracker_config.clone(), config.gate_for(s), model()).map_err(model_error)?,
                    tracker_config,
                    geometry: s.geometry(),
                    jitter: (config.online_noise).then(|| SensorJitter::new(s)).flatten(),
                    calibration_var: s.tip_offset_sd().powi(2),
                    stale_ns: s.stale_timeout_ns(),
                    rotation: Matrix3::identity(),
                    dof: s.dof.unwrap_or(6),
                    shaft_dofs: s.shaft_coils.iter().map(|c| c.dof.unwrap_or(6)).collect(),
                    not_a_rotation: 0,
                    last_valid_arrival_ns: None,
                    latest: None,
                    in_center: false,
                    updates: 0,
                    tracker_rejected: 0,
                    retired: TrackerRejections::default(),
                    duplicates: 0,
                    without_probe_pose: 0,
                    clutter: 0,
                    follows: None,
                    without_reference: 0,
                    nis_sum: 0.0,
                    nis_count: 0,
                    center_rejected: Rejections::default(),
                    central_rejected: 0,
                    via_coil: s.shaft_coils.iter().position(|c| Some(&c.device) == s.clock_via.as_ref()),
                    ranges: match s.kind {
                        SensorKind::Acoustic => Some(crate::acoustic::tracker(s, config.gate().probability, config.gate_reinit_after, model()).map_err(model_error)?),
                        _ => None,
                    },
                    beacon_sd: s.beacon_sd_mm.unwrap_or(crate::datasheet::BEACON_SD_MM),
                })
            })
            .collect::<Result<Vec<_>, EstimatorError>>()?;
        let mut sensors = sensors;
        for (s, f) in sensors.iter_mut().zip(follows) {
            s.follows = f;
        }
        let n = sensors.len();
        let (window_ns, future_tolerance_ns) = (config.reorder_window_ns(), config.future_tolerance_ns());
        let wants = |f: fn(&Method) -> bool| n > 0 && (methods.iter().any(f) || f(&config.method));
        // The EM-correcting methods share the center's restart of a refused first track.
        let center = if wants(|m| m.fusion().is_some() || m.corrects_em()) {
            // The center's model must be the trackers' (their errors share its process noise).
            let c = FusionCenterConfig { sensors: n, window_ns, future_tolerance_ns };
            Some(FusionCenter::new(c, model()).map_err(|e| EstimatorError::config("sensors", e.to_string()))?)
        } else {
            None
        };
        let central = if wants(|m| *m == Method::Centralized) {
            let c = CentralizedConfig { sensors: n, window_ns, future_tolerance_ns, init_derivative_var: [INIT_VELOCITY_VAR, INIT_ACCELERATION_VAR] };
            Some(CentralizedFilter::new(c, model()).map_err(|e| EstimatorError::config("sensors", e.to_string()))?)
        } else {
            None
        };
        let geometries: Vec<Geometry> = sensors.iter().map(|s| s.geometry.clone()).collect();
        let mut corrections = Vec::new();
        let mut correcting: Vec<Method> = methods.iter().copied().chain([config.method]).filter(|m| m.corrects_em()).collect();
        correcting.sort();
        correcting.dedup();
        for m in correcting {
            let em = config.sensors.iter().position(|s| s.kind == SensorKind::Em && !s.shaft_coils.is_empty()).or_else(|| config.sensors.iter().position(|s| s.kind == SensorKind::Em));
            if let Some(c) = EmCorrection::new(m, config, config.sensors[em.unwrap_or(0)].tracker_config(), &geometries, &schedule)? {
                corrections.push(c);
            }
        }
        Ok(Estimator {
            corrections,
            method: config.method,
            names: config.sensors.iter().map(|s| s.name.clone()).collect(),
            probes: config.sensors.iter().map(Probe::new).collect(),
            sensors,
            center,
            central,
            clocks: SensorClocks::new(config)?,
            motion,
            future_tolerance_ns,
            log: None,
            reference,
            on_reference_lost: config.on_reference_lost,
            disagreement: Disagreement::new(
                &config.sensors.iter().map(|s| matches!(s.kind, SensorKind::Optical | SensorKind::Em | SensorKind::Position | SensorKind::Us)).collect::<Vec<_>>(),
            ),
            direct: config.sensors.iter().map(|s| s.flexible.is_none()).collect(),
            coil_frames_seen: 0,
            last_arrival_ns: None,
            orientation: config
                .sensors
                .iter()
                .position(|s| s.kind == SensorKind::Optical)
                .or_else(|| config.sensors.iter().position(|s| s.kind == SensorKind::Em))
                .map(|a| ToolOrientation::new(a, &config.sensors[a].name)),
        })
    }

    /// Keep every measurement made (for the PCRLB of an evaluation).
    pub fn keep_measurements(&mut self) {
        self.log.get_or_insert_with(Vec::new);
    }

    pub fn measurements(&self) -> &[Measurement] {
        self.log.as_deref().unwrap_or_default()
    }

    pub fn method(&self) -> Method {
        self.method
    }

    /// Short name, written into recordings and status messages.
    pub fn name(&self) -> &'static str {
        self.method.name()
    }

    /// A sample of `sensor`: `t_sensor_ns` on the sensor's clock (the OpenIGTLink timestamp),
    /// `t_arrival_ns` on the reference clock. Anything wrong with it is counted, never an error.
    pub fn on_sample(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample) {
        if sensor >= self.sensors.len() {
            return;
        }
        // What the clocks learned from the samples before this one, learned now whether or not
        // `idle` ran since: a shaft coil's or an image's time (`guess`) must not depend on when
        // the service was idle, or a replay would not repeat the live run.
        self.clocks.flush();
        self.last_arrival_ns = Some(self.last_arrival_ns.map_or(t_arrival_ns, |a| a.max(t_arrival_ns)));
        if self.reference.as_ref().is_some_and(|r| r.sensor == sensor) {
            return self.on_reference(sensor, t_sensor_ns, t_arrival_ns, sample);
        }
        let mapped;
        let sample = match self.sensors[sensor].follows {
            None => sample,
            Some(to_ref_tracker) => match self.through_reference(sensor, t_sensor_ns, &to_ref_tracker, sample) {
                Some(m) => {
                    mapped = m;
                    &mapped
                }
                None => {
                    self.sensors[sensor].without_reference += 1;
                    return;
                }
            },
        };
        let s = &mut self.sensors[sensor];
        // The sample's white covariance (geometry.rs), where it differs from r, and the q bank's.
        let mut white = None;
        let mut bank = None;
        let (z, r, rotation, pose) = match (sample, s.kind) {
            (Sample::ClockVia { matrix }, _) => return self.clocks.via(sensor, t_sensor_ns, matrix),
            (Sample::ShaftCoil { index, matrix }, SensorKind::Em) => return self.on_shaft_coil(sensor, *index, t_sensor_ns, matrix),
            (Sample::ShaftCoil { .. }, _) => return,
            (Sample::Ranges { mm }, SensorKind::Acoustic) => return self.on_ranges(sensor, t_sensor_ns, t_arrival_ns, mm),
            (Sample::Ranges { .. }, _) | (_, SensorKind::Acoustic) => return,
            (Sample::Probe { matrix }, SensorKind::Us) => {
                // The probe is on the clock reference's tracker.
                if let Some(p) = self.probes[sensor].as_mut() {
                    p.pose(t_sensor_ns, matrix);
                    if let Some((t, r, tr)) = p.latest().filter(|l| l.0 == t_sensor_ns) {
                        self.clocks.probe_pose(sensor, t, &r, &tr);
                    }
                }
                return;
            }
            // Line of sight lost: nothing to measure; the trackers predict on, staleness decides.
            (Sample::Invalid { .. }, _) | (Sample::Probe { .. }, _) | (_, SensorKind::Force | SensorKind::Reference) => return,
            // A POSITION of an ultrasound sensor's device is the detection in the image.
            (Sample::ImagePoint { xy }, SensorKind::Us) => self.us_measurement(sensor, t_sensor_ns, *xy),
            (Sample::Pose { matrix }, SensorKind::Us) => self.us_measurement(sensor, t_sensor_ns, [matrix[0][3], matrix[1][3]]),
            (Sample::ImagePoint { .. }, _) => return,
            (Sample::Pose { matrix }, _) => {
                if tiptrack_core::orientation_tracker::check_rotation(&crate::geometry::rotation_of(matrix)).is_err() {
                    s.not_a_rotation += 1;
                    return;
                }
                if let Some(noise) = s.jitter.as_mut().and_then(|j| j.push(t_sensor_ns, matrix)) {
                    s.geometry.set_white(noise.noise_mm, noise.orientation_noise_deg);
                    for c in &mut self.corrections {
                        c.set_noise(sensor, &s.geometry);
                    }
                    self.clocks.set_noise(sensor, &s.geometry);
                }
                let (tip, rotation) = s.geometry.tip(matrix);
                let mut r = s.geometry.covariance(&rotation);
                if let (Some(_), Some(reference)) = (s.follows, self.reference.as_ref()) {
                    r += reference.covariance(&tip, reference.hold_s(self.clocks.guess(sensor, t_sensor_ns)));
                }
                white = Some(s.geometry.white_covariance(&rotation));
                bank = Some(s.geometry.bank_covariance(&rotation));
                Some((tip, r, rotation, *matrix))
            }
        }
        .map_or((None, None, None, None), |(z, r, rot, pose)| (Some(z), Some(r), Some(rot), Some(pose)));
        let (Some(z), Some(r), Some(rotation), Some(pose)) = (z, r, rotation, pose) else { return };
        let s = &mut self.sensors[sensor];
        let zv = Vector::<3>::from(z);
        let (t_ns, r) = match self.clocks.place(sensor, t_sensor_ns, &pose, &zv, &r, t_arrival_ns + self.future_tolerance_ns) {
            Placement::Duplicate => {
                s.duplicates += 1;
                return;
            }
            Placement::FromTheFuture => {
                s.center_rejected.from_the_future += 1;
                return;
            }
            Placement::Held => return, // counted by the clocks
            Placement::At { t_ns, timing } => (t_ns, timing.map_or(r, |c| r + c)),
        };
        if s.kind == SensorKind::Us && !self.near_a_live_track(sensor, t_ns, t_arrival_ns, &zv, &r) {
            self.sensors[sensor].clutter += 1;
            return;
        }
        let s = &mut self.sensors[sensor];
        // From the future (a wrong clock offset, or one not found yet): refused before the local
        // tracker sees it, or every later sample would be older than it and refused too.
        if t_ns > t_arrival_ns + self.future_tolerance_ns {
            s.center_rejected.from_the_future += 1;
            return;
        }
        if let Some(o) = self.orientation.as_mut() {
            let var = s.geometry.orientation_var();
            if o.anchor == sensor {
                o.on_anchor(t_ns, &rotation, var, if s.kind == SensorKind::Em { s.dof } else { 6 });
            } else if s.kind == SensorKind::Em && self.direct[sensor] {
                o.on_source(SourceId { sensor, coil: None }, s.dof, t_ns, &rotation, var);
            }
        }
        // Scored by the q bank, then its block's q fixed before any filter predicts into it.
        // (With the sample's white covariance: a bias, the field's or the clock's, is no noise
        // between two samples.)
        self.motion.observe(sensor, t_ns, &zv, bank.as_ref().or(white.as_ref()).unwrap_or(&r));
        self.motion.decide(t_ns);
        let s = &mut self.sensors[sensor];
        let update = s.tracker.update(t_ns, &zv, Some(&r));
        let Some(track) = s.counted(update) else { return };
        if let Some(u) = &track.update {
            s.nis_sum += u.nis;
            s.nis_count += 1;
        }
        s.latest = Some((z, r));
        s.rotation = rotation;
        s.last_valid_arrival_ns = Some(t_arrival_ns);
        if self.direct[sensor] && self.disagreement.compares(sensor) {
            self.compare(sensor, t_ns, t_arrival_ns, &zv, &r);
        }
        let s = &mut self.sensors[sensor];
        if let Some(log) = self.log.as_mut() {
            log.push(Measurement { sensor, t_ns, arrival_ns: t_arrival_ns, z: z.into(), r: block3(&r) });
        }
        // The clock's σ where a correction takes this sensor's samples (its timing error is one
        // for all of them: em_correction.rs carries it as such).
        let timing_sd_s = if self.corrections.iter().any(|c| c.em == sensor) {
            self.clocks.offset_sd_s(sensor)
        } else {
            0.0
        };
        if self.corrections.iter().any(|c| c.em == sensor && c.learns_from_itself()) {
            // A rigid tool's one EM sensor is its own shaft coil (em_correction.rs).
            for c in self.corrections.iter_mut().filter(|c| c.em == sensor) {
                c.on_coil(SELF_COIL, t_ns, timing_sd_s, &pose);
            }
        }
        let noise = Noise { r: &r, white: white.as_ref().unwrap_or(&r), timing_sd_s };
        for c in &mut self.corrections {
            c.on_measurement(sensor, t_ns, t_arrival_ns, &pose, &z, &noise, &track);
        }
        if let Some(c) = self.central.as_mut() {
            if c.on_measurement(sensor, t_ns, &zv, &r, t_arrival_ns).is_err() {
                s.central_rejected += 1;
            }
        }
        match self.center.as_mut() {
            None => s.updates += 1,
            Some(center) => Self::to_center(center, s, sensor, &track, t_arrival_ns, self.motion.schedule()),
        }
    }

    /// One epoch of an acoustic sensor's ranges: placed on its (configured) clock, through its
    /// range-only tracker, its track to the fusion center(s) like any other.
    fn on_ranges(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, ranges: &[f64]) {
        let latest = t_arrival_ns + self.future_tolerance_ns;
        // An online clock reads the epoch's time from its own multilateration (the tip, with k as
        // known now); an epoch with fewer than 4 ranges is placed where the clock puts it.
        let fix = self.sensors[sensor].ranges.as_ref().and_then(|t| t.fix(ranges));
        let placed = match &fix {
            Some((z, r)) => self.clocks.place(sensor, t_sensor_ns, &crate::config::IDENTITY, &Vector::<3>::from(*z), r, latest),
            None => {
                let z = self.sensors[sensor].ranges.as_ref().and_then(RangeTracker::state).map_or_else(Vector::<3>::zeros, |(x, _)| Vector::<3>::new(x[0], x[1], x[2]));
                self.clocks.place_unmeasured(sensor, t_sensor_ns, &z, latest)
            }
        };
        let (t_ns, timing) = match placed {
            Placement::Duplicate => {
                self.sensors[sensor].duplicates += 1;
                return;
            }
            Placement::FromTheFuture => {
                self.sensors[sensor].center_rejected.from_the_future += 1;
                return;
            }
            Placement::Held => return,
            Placement::At { t_ns, timing } => (t_ns, timing),
        };
        self.motion.decide(t_ns);
        let hint = self.tip_hint(t_ns, t_arrival_ns);
        let s = &mut self.sensors[sensor];
        let Some(update) = s.ranges.as_mut().map(|t| t.update_timed(t_ns, ranges, hint, timing)) else { return };
        let Some(track) = s.counted(update) else { return };
        let Some(tracker) = s.ranges.as_ref() else { return };
        // Its NIS (one degree of freedom per range) is the tracker's own (`status`).
        let (nis, dof) = tracker.nis();
        (s.nis_sum, s.nis_count) = (3.0 * nis, dof);
        let z = Vector3::new(track.x[0], track.x[1], track.x[2]);
        let r = track.p.fixed_view::<3, 3>(0, 0).into_owned();
        s.latest = Some((z, r));
        s.last_valid_arrival_ns = Some(t_arrival_ns);
        let noise = Noise { r: &r, white: &r, timing_sd_s: 0.0 };
        for c in &mut self.corrections {
            c.on_measurement(sensor, t_ns, t_arrival_ns, &crate::config::IDENTITY, &z, &noise, &track);
        }
        if let Some(c) = self.central.as_mut() {
            let (used, (k, k_var)) = tracker.last_update();
            let epoch = tiptrack_core::fusion::RangeEpoch {
                beacons: used.iter().map(|&i| tracker.config.beacons[i]).collect(),
                ranges: used.iter().map(|&i| ranges[i]).collect(),
                range_sd_mm: tracker.config.range_sd_mm,
                scale: k,
                scale_var: k_var,
                start: (Vector::<3>::from(z), r),
            };
            // A start (no ranges used: the multilateration) starts the filter if it has nothing
            // yet, as any sensor's first position does; else the ranges update it.
            let refused = if epoch.ranges.is_empty() {
                c.estimate(t_ns).is_err() && c.on_measurement(sensor, t_ns, &Vector::<3>::from(z), &r, t_arrival_ns).is_err()
            } else {
                c.on_ranges(sensor, t_ns, epoch, t_arrival_ns).is_err()
            };
            if refused {
                s.central_rejected += 1;
            }
        }
        match self.center.as_mut() {
            None => s.updates += 1,
            Some(center) => match center.on_track(sensor, &track, t_arrival_ns) {
                Ok(_) => {
                    s.updates += 1;
                    s.in_center = true;
                }
                Err(e) => s.center_rejected.count(&e),
            },
        }
    }

    /// Where a live posed sensor's local track puts the tip at `t_ns` (an acoustic start from 3
    /// ranges picks its mirror solution by it).
    fn tip_hint(&self, t_ns: i64, arrival_ns: i64) -> Option<Vector3<f64>> {
        (0..self.sensors.len()).filter(|&i| self.sensors[i].ranges.is_none() && self.is_live(i, arrival_ns)).find_map(|i| {
            let (x, _) = self.sensors[i].tracker.predict_to(t_ns)?;
            Some(Vector3::new(x[0], x[1], x[2]))
        })
    }

    /// A pose (or an invalid mark) of the tracked reference.
    fn on_reference(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample) {
        let t_ns = self.clocks.guess(sensor, t_sensor_ns);
        let Some(r) = self.reference.as_mut() else { return };
        match sample {
            Sample::Pose { matrix } => r.on_pose(t_ns, t_arrival_ns, matrix),
            Sample::Invalid { .. } => r.invalid += 1,
            _ => {}
        }
    }

    /// A follower's sample with its poses in Reference; `None` without a reference pose near its time.
    fn through_reference(&self, sensor: usize, t_sensor_ns: i64, to_ref_tracker: &Mat4, sample: &Sample) -> Option<Sample> {
        let reference = self.reference.as_ref()?;
        let t_ns = self.clocks.guess(sensor, t_sensor_ns);
        let map = |m: &Mat4| reference.map(t_ns, to_ref_tracker, m);
        Some(match sample {
            Sample::Pose { matrix } => Sample::Pose { matrix: map(matrix)? },
            Sample::ClockVia { matrix } => Sample::ClockVia { matrix: map(matrix)? },
            Sample::Probe { matrix } => Sample::Probe { matrix: map(matrix)? },
            Sample::ShaftCoil { index, matrix } => Sample::ShaftCoil { index: *index, matrix: map(matrix)? },
            other => other.clone(),
        })
    }

    /// A shaft coil's pose: to the online clock if it is the sensor's `clock_via`, and to the
    /// EM-correcting methods on the reference clock as the sensor's clock is known now.
    fn on_shaft_coil(&mut self, sensor: usize, index: usize, t_sensor_ns: i64, matrix: &Mat4) {
        let rotation = self.sensors[sensor].geometry.to_reference().0 * crate::geometry::rotation_of(matrix);
        if tiptrack_core::orientation_tracker::check_rotation(&rotation).is_err() {
            self.sensors[sensor].not_a_rotation += 1;
            return;
        }
        if self.sensors[sensor].via_coil == Some(index) {
            self.clocks.via(sensor, t_sensor_ns, matrix);
        } else {
            self.clocks.shaft_coil(sensor, index, t_sensor_ns, matrix);
        }
        // Placed as the sensor's own samples are, its timing uncertainty carried (em_correction.rs).
        let t_ns = self.clocks.guess(sensor, t_sensor_ns);
        if let Some(o) = self.orientation.as_mut() {
            // The datasheet's figure (a shaft coil's own jitter is not tracked here).
            let dof = self.sensors[sensor].shaft_dofs.get(index).copied().unwrap_or(6);
            let var = crate::datasheet::orientation_noise_deg(SensorKind::Em, dof).to_radians().powi(2);
            o.on_source(SourceId { sensor, coil: Some(index) }, dof, t_ns, &rotation, var);
        }
        // Decided here whatever the methods asked for: a method's numbers must not depend on
        // which others ran beside it (montecarlo runs them all in one pass, replay one).
        self.motion.decide(t_ns);
        if self.corrections.is_empty() {
            return;
        }
        let timing_sd_s = self.clocks.offset_sd_s(sensor);
        for c in self.corrections.iter_mut().filter(|c| c.em == sensor) {
            c.on_coil(index, t_ns, timing_sd_s, matrix);
        }
        // A flexible tip coil is compared with the optical by its shaft coil (disagreement.rs).
        if let Some(c) = self.corrections.first().filter(|c| c.em == sensor && !self.direct[sensor]) {
            if let Some((t, b, cov)) = c.new_bias(&mut self.coil_frames_seen) {
                self.disagreement.observe(c.em, c.optical, t, b, cov);
            }
        }
    }

    fn us_measurement(&mut self, sensor: usize, t_sensor_ns: i64, xy: [f64; 2]) -> Option<(Vector3<f64>, Matrix<3, 3>, Matrix3<f64>, Mat4)> {
        if let Some(p) = self.probes[sensor].as_ref() {
            let (z, r) = p.in_probe(xy);
            self.clocks.detection_in_probe(sensor, t_sensor_ns, &z, &r);
        }
        let t = self.clocks.guess(sensor, t_sensor_ns);
        match self.probes[sensor].as_ref().and_then(|p| p.tip(t, xy)) {
            Some((z, r)) => Some((z, r, Matrix3::identity(), crate::config::IDENTITY)),
            None => {
                self.sensors[sensor].without_probe_pose += 1;
                None
            }
        }
    }

    fn to_center(center: &mut FusionCenter<6>, s: &mut SensorState, sensor: usize, track: &LocalTrack<6>, arrival_ns: i64, schedule: &Arc<QSchedule>) {
        match center.on_track(sensor, track, arrival_ns) {
            Ok(_) => {
                s.updates += 1;
                s.in_center = true;
            }
            Err(r) => {
                s.center_rejected.count(&r);
                let first = track.update.is_none() || matches!(r, Rejection::NotInitialised { .. });
                if first && !s.in_center {
                    if let Ok(t) = LocalTracker::with_gate(s.tracker_config.clone(), s.gate, Box::new(ScheduledVelocity::new(schedule.clone(), 0.0))) {
                        s.retired.add(&s.tracker.rejections());
                        s.tracker = t;
                    }
                }
            }
        }
    }

    /// Validation gate of a detection (ultrasound: clutter is reported in place of the tip now and
    /// then, anywhere in the image): `z` is taken if some live optical or EM tracker, moved to `t`,
    /// puts the tip within the χ²₃ gate of it (S = P + R). Any one suffices, so that a bent tip (the
    /// optical wrong) or a distorted field (the EM off) does not refuse a true detection. With no
    /// optical or EM sensor configured the detections are all there is and are taken; with some
    /// configured but none live (a blackout, a clock not found yet) a lone detection cannot be told
    /// from clutter — and a swept probe sees clutter more often than the tip — so it is refused.
    fn near_a_live_track(&self, sensor: usize, t_ns: i64, arrival_ns: i64, z: &Vector<3>, r: &Matrix<3, 3>) -> bool {
        let mut witnesses = false;
        for (i, o) in self.sensors.iter().enumerate() {
            if i == sensor || !matches!(o.kind, SensorKind::Optical | SensorKind::Em) {
                continue;
            }
            witnesses = true;
            if !self.is_live(i, arrival_ns) {
                continue;
            }
            let (Some(f), Some(last)) = (o.tracker.filter(), o.tracker.last_time()) else { continue };
            let threshold = o.tracker.gate_threshold();
            if threshold.is_infinite() {
                return true; // that tracker gates nothing: neither does this
            }
            // The detection is older than the track (video lags): back along the velocity, the
            // covariance grown as over the same interval forward (a conservative spread).
            let dt = t_ns - last;
            let model = o.tracker.model();
            let x = model.predict_state(&f.x, dt);
            let p = model.predict_covariance(&f.p, dt.abs());
            let nu: Vector<3> = z - x.fixed_rows::<3>(0);
            let s = p.fixed_view::<3, 3>(0, 0) + r;
            if s.try_inverse().is_some_and(|si| (nu.transpose() * si * nu)[(0, 0)] <= threshold) {
                return true;
            }
        }
        !witnesses
    }

    /// This measurement against every other compared, live sensor's track moved to its time.
    fn compare(&mut self, sensor: usize, t_ns: i64, arrival_ns: i64, z: &Vector<3>, r: &Matrix<3, 3>) {
        for j in 0..self.sensors.len() {
            if j == sensor || !self.direct[j] || !self.disagreement.compares(j) || !self.is_live(j, arrival_ns) {
                continue;
            }
            let o = &self.sensors[j];
            let (Some(f), Some(last)) = (o.tracker.filter(), o.tracker.last_time()) else { continue };
            let dt = t_ns - last;
            let model = o.tracker.model();
            let x = model.predict_state(&f.x, dt);
            let p = model.predict_covariance(&f.p, dt.abs());
            let d: Vector3<f64> = z - x.fixed_rows::<3>(0);
            self.disagreement.observe(sensor, j, t_ns, d, r + p.fixed_view::<3, 3>(0, 0));
        }
    }

    fn is_live(&self, i: usize, t_ns: i64) -> bool {
        let s = &self.sensors[i];
        s.last_valid_arrival_ns.is_some_and(|a| t_ns - a <= s.stale_ns)
    }

    /// The freshest live sensor (ties: lower index).
    fn freshest(&self, live: &[bool]) -> Option<usize> {
        self.sensors
            .iter()
            .enumerate()
            .filter(|(i, _)| live[*i])
            .filter_map(|(i, s)| s.ranges.as_ref().map_or_else(|| s.tracker.last_time(), RangeTracker::last_time).map(|t| (t, i)))
            .fold(None::<(i64, usize)>, |best, c| match best {
                Some(b) if b.0 >= c.0 => Some(b),
                _ => Some(c),
            })
            .map(|(_, i)| i)
    }

    /// The tip at reference time `t_ns` by the configured method, or `None` when nothing current
    /// is known.
    pub fn output(&mut self, t_ns: i64) -> Option<FusedTip> {
        self.output_as(t_ns, self.method)
    }

    /// The tip at `t_ns` by `method` (one of those the estimator was built for).
    pub fn output_as(&mut self, t_ns: i64, method: Method) -> Option<FusedTip> {
        if self.on_reference_lost == ReferenceLost::Stop && self.reference.as_ref().is_some_and(|r| !r.is_live(t_ns)) {
            return None;
        }
        if let Some(kind) = method.raw_kind() {
            let i = self.sensors.iter().position(|s| s.kind == kind)?;
            let s = &self.sensors[i];
            let (z, r) = s.latest?;
            let x = Vector::<6>::new(z[0], z[1], z[2], 0.0, 0.0, 0.0);
            let r = r + Matrix::<3, 3>::identity() * s.calibration_var;
            return Some(FusedTip { t_ns, tip_to_reference: tip_matrix(&s.rotation, &x), position_cov: block3(&r), heading_cov: None, rotation_cov: None, sources: vec![i] });
        }
        let live: Vec<bool> = (0..self.sensors.len()).map(|i| self.is_live(i, t_ns)).collect();
        let freshest = self.freshest(&live)?;
        // Ranges say nothing of the orientation: it is borrowed from a live posed sensor.
        let posed: Vec<bool> = live.iter().zip(&self.sensors).map(|(l, s)| *l && s.kind != SensorKind::Acoustic).collect();
        // The instrument's orientation as tracked (orientation.rs), with its tool z's covariance;
        // without a track updated lately (every source out of sight), the freshest posed
        // sensor's rotation as it came, the better guess then.
        let oriented = self.orientation.as_ref().and_then(|o| o.at(t_ns)).filter(|o| o.current);
        let borrowed = self.sensors[self.freshest(&posed).unwrap_or(freshest)].rotation;
        let mut rotation = oriented.map_or(borrowed, |o| o.estimate.rotation);
        let mut heading_cov = oriented.map(|o| block3(&o.estimate.axis(&Vector3::z()).1));
        let mut rotation_cov = oriented.map(|o| block3(&o.estimate.rotation_cov()));
        // The bend is found against the shaft's pose (deflection.rs: the optical's, else a shaft
        // coil's): the tip's axis is turned from the tracked rotation only while the optical
        // carries it, or the bend's plane would be read in another frame than it was found in.
        let tool = oriented.filter(|o| o.anchored).map(|o| (o.estimate.rotation, o.estimate.rotation_cov()));
        let (x, p, sources) = match method {
            Method::Interim => {
                let s = &self.sensors[freshest];
                // A track stamped after t (sensor clock ahead) is used as it is, never predicted backwards.
                let (x, p) = match s.ranges.as_ref() {
                    Some(r) => r.predict_to(t_ns).or_else(|| r.state())?,
                    None => s.tracker.predict_to(t_ns).or_else(|| s.tracker.filter().map(|f| (f.x, f.p)))?,
                };
                (x, p, vec![freshest])
            }
            Method::AcousticOnly => {
                let i = self.sensors.iter().position(|s| s.kind == SensorKind::Acoustic)?;
                if !live[i] {
                    return None;
                }
                let s = &self.sensors[i];
                let r = s.ranges.as_ref()?;
                let (x, mut p) = r.predict_to(t_ns).or_else(|| r.state())?;
                // The beacons' registration error: a bias of the session, carried whole.
                if let Some(b) = r.beacon_bias_cov(s.beacon_sd) {
                    let mut pos = p.fixed_view_mut::<3, 3>(0, 0);
                    pos += b;
                }
                (x, p, vec![i])
            }
            Method::Centralized => {
                let g = self.central.as_ref()?.estimate(t_ns).ok()?;
                (g.x, g.p, (0..live.len()).filter(|&i| live[i]).collect())
            }
            m if m.corrects_em() => {
                let c = self.corrections.iter_mut().find(|c| c.method == m)?;
                // The tip's axis through the bend: the optical tool's rotation turned from the
                // straight tip's axis to it (the tool's own roll kept), with its covariance.
                if let Some(a) = c.tip_axis(t_ns, tool.as_ref().map(|(r, p)| (r, p))) {
                    rotation = turn_onto(&a.straight, &a.axis) * a.tool_rotation;
                    heading_cov = Some(block3(&a.cov));
                    // The bent tip's rotation: across its axis the axis' covariance, about it
                    // the tool's roll as tracked (else the optical's noise).
                    let roll_var = tool.as_ref().map_or_else(|| self.sensors[c.optical].geometry.orientation_var(), |(_, p)| (a.axis.transpose() * p * a.axis)[0]);
                    rotation_cov = Some(block3(&(a.cov + a.axis * a.axis.transpose() * roll_var)));
                } else if c.bends() {
                    // No shaft pose to turn the bend from: the freshest pose's rotation as it came
                    // (the tip coil's, along the bent tip), no covariance claimed.
                    rotation = borrowed;
                    (heading_cov, rotation_cov) = (None, None);
                }
                let (x, mut p, used) = c.fuse(t_ns)?;
                // The EM is corrected against the optical: the fused tip carries the optical
                // tool's calibration error whole, whatever the weights (the other fusion methods'
                // tips carry a weighted part of each sensor's: not modelled).
                let var = self.sensors.iter().find(|s| s.kind == SensorKind::Optical).map_or(0.0, |s| s.calibration_var);
                for i in 0..3 {
                    p[(i, i)] += var;
                }
                (x, p, used.into_iter().filter(|&i| live[i]).collect())
            }
            m => {
                let center = self.center.as_mut()?;
                let f = center.fuse_with(t_ns, m.fusion()?).ok()?;
                let sources = center.used_sensors().iter().copied().filter(|&i| live[i]).collect();
                (f.x, f.p, sources)
            }
        };
        let mut position_cov = block3(&p);
        let corrected = if method.corrects_em() { self.corrections.iter().find(|c| c.method == method).map(|c| c.em) } else { None };
        if let Some(w) = self.disagreement.widening(&sources, corrected) {
            for (i, row) in position_cov.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v += w[(i, j)];
                }
            }
        }
        Some(FusedTip { t_ns, tip_to_reference: tip_matrix(&rotation, &x), position_cov, heading_cov, rotation_cov, sources })
    }

    /// Work that may wait until the outputs have gone out (the online clocks' learning from the
    /// samples placed so far). Outputs do not depend on when it is called: it runs anyway before
    /// the next sample is placed.
    pub fn idle(&mut self) {
        self.clocks.flush();
    }

    pub fn status(&self) -> Vec<SensorStatus> {
        let sequences = self.center.as_ref().map(|c| c.sensor_status());
        self.sensors
            .iter()
            .enumerate()
            .map(|(i, s)| {
                let r = &s.center_rejected;
                SensorStatus {
                    sensor: self.names[i].clone(),
                    updates: self.reference.as_ref().filter(|r| r.sensor == i).map_or(s.updates, |r| r.updates),
                    rejected: s.tracker_rejected + s.clutter + s.without_reference + s.not_a_rotation + r.total() + self.clocks.held(i),
                    duplicates: s.duplicates,
                    last_update_ns: s.tracker.last_time(),
                    without_probe_pose: s.without_probe_pose,
                    clutter: s.clutter,
                    without_reference: s.without_reference,
                    not_a_rotation: s.not_a_rotation,
                    disagreement: self.disagreement.status(i, &self.names),
                    reference: self.reference.as_ref().filter(|r| r.sensor == i).map(|r| r.status(self.last_arrival_ns, self.on_reference_lost)),
                    nis_sum: s.nis_sum,
                    nis_count: s.nis_count,
                    tracker: {
                        let mut t = s.retired;
                        t.add(&s.tracker.rejections());
                        TrackerCounts { gated: t.gated, reinitialised: t.reinitialised, non_finite: t.non_finite, bad_covariance: t.bad_covariance, time_went_backwards: t.time_went_backwards, numerical: t.numerical }
                    },
                    acoustic: s.ranges.as_ref().map(crate::acoustic::status),
                    noise: s.jitter.as_ref().map(SensorJitter::status),
                    center_rejected: self.center.as_ref().map(|_| CenterRejections {
                        too_late: r.too_late,
                        from_the_future: r.from_the_future,
                        out_of_order: r.out_of_order_within_sensor,
                        duplicate: r.duplicate,
                        bad_input: r.bad_input,
                        not_initialised: r.not_initialised + r.unknown_sensor,
                    }),
                    center_sequence: sequences.as_ref().and_then(|q| q.get(i)).map(|q| CenterSequence { exact: q.exact, reordered: q.reordered, gaps: q.gaps, fallbacks: q.fallbacks }),
                }
            })
            .collect()
    }

    /// What each EM-correcting method asked for knows (bias, its covariances, gates, changes).
    pub fn em_corrections(&self) -> Vec<EmCorrectionStatus> {
        self.corrections.iter().map(EmCorrection::status).collect()
    }

    /// What the instrument's orientation track knows (orientation.rs); `None` without a posed sensor.
    pub fn orientation(&self) -> Option<OrientationStatus> {
        self.orientation.as_ref().map(ToolOrientation::status)
    }

    /// Measurements the centralized filter refused or failed on (all sensors).
    pub fn centralized_rejected(&self) -> u64 {
        self.sensors.iter().map(|s| s.central_rejected).sum::<u64>() + self.central.as_ref().map_or(0, |c| c.filter_failures())
    }

    /// Every sensor's clock (configured, or as found online).
    /// The motion's white-acceleration intensity q in force now (mm²/s³): found online
    /// (`adaptive_process_noise`, motion_noise.rs), else the configured `process_noise`.
    pub fn motion_q_mm2_s3(&self) -> f64 {
        self.motion.q()
    }

    pub fn clocks(&self) -> Vec<ClockStatus> {
        (0..self.sensors.len()).map(|i| self.clocks.status(i)).collect()
    }

    /// Samples the online clock estimation refused (all sensors).
    pub fn clock_refused(&self) -> u64 {
        (0..self.sensors.len()).map(|i| self.clocks.status(i).refused.unwrap_or(0)).sum()
    }
}
