//! Every sample on the reference clock: a configured sensor's by its fixed offset, an online
//! sensor's by the live estimate of its clock against the reference sensor
//! (tiptrack_core::clock_estimation::live), which also learns from it.
//!
//! An online sensor's clock is read from its tip against the reference sensor's tip, or, with
//! `clock_via`, from another tool of its tracker rigid with the reference tool (e.g. the EM0 coil
//! on the shaft against the optical marker mapped to EM0's origin). A sample is placed by the estimate as it stands on arrival, and its covariance
//! grows by the timing uncertainty v v' σ_t² (σ_t the mapped time's 1σ, v the tip velocity). A
//! sample the estimate would place before its predecessor is held back (counted, not measured).
//!
//! Every method places samples here, so they see the same times (and replay is exact: the
//! estimator is a deterministic function of the samples in arrival order).

use serde::Serialize;
use tiptrack_core::clock_estimation::{LiveClocks, LiveRole, LiveSensor, OffsetFilterConfig};
use tiptrack_core::{Clock, Matrix, Nanos, Vector};

use nalgebra::{Matrix3, Vector3};

use crate::config::{EstimatorConfig, Mat4, SensorClock, SensorConfig, SensorKind, DEFAULT_CLOCK_OFFSET_SD_MS};
use crate::datasheet;
use crate::error::EstimatorError;
use crate::geometry::Geometry;

/// The group of the live clocks where online sensors' tips are read against the reference tip
/// (a sensor with `clock_via` has a group of its own).
const TIP_GROUP: usize = 0;
/// A typical distance from an ultrasound probe's marker to the imaged tip (mm): the lever of the
/// probe's orientation noise on the reference tip mapped into it.
const PROBE_LEVER_MM: f64 = 100.0;

/// σ² per axis of a probe stream (the reference tip mapped into the probe): the reference's own
/// noise there, and the probe pose's, its orientation over PROBE_LEVER_MM.
fn probe_stream_var(reference: &Geometry) -> f64 {
    let lever_var = reference.orientation_var() * PROBE_LEVER_MM.powi(2);
    reference.clock_var() + datasheet::noise_mm(SensorKind::Optical, 6).powi(2) + lever_var
}

/// Where a sample goes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Placement {
    /// Reference time, and the covariance its timing uncertainty adds (`None`: a configured
    /// clock, nothing added).
    At { t_ns: Nanos, timing: Option<Matrix<3, 3>> },
    /// Same sensor timestamp as the previous sample (PLUS resending a frame).
    Duplicate,
    /// The online estimate placed it at or before its predecessor: not measured.
    Held,
    /// It would be placed after `latest_ns` (a stamp from the future: a clock that jumped, a wrong
    /// offset): refused before anything learns from it, so that the samples after it still come
    /// after their predecessor.
    FromTheFuture,
}

/// What the service knows about one sensor's clock (the `clock` object of its status).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClockStatus {
    /// `"online"` (found live) or `"configured"` (`clock_offset_ms`).
    pub source: &'static str,
    /// Online: the sensor it is found against.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference: Option<String>,
    /// Sensor clock − reference clock (ms) at `at_ns`.
    pub offset_ms: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub offset_sd_ms: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drift_ppm: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drift_sd_ppm: Option<f64>,
    /// The offset's σ is within 2 ms (the estimator's `converged_sd_ms`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub converged: Option<bool>,
    /// Seconds of motion that informed the estimate (none: no timing information).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub motion_s: Option<f64>,
    /// Seconds of motion after which the offset σ first came within the 2 ms.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub converged_after_motion_s: Option<f64>,
    /// Reference time the offset is given at (the last sample the estimator used).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub at_ns: Option<Nanos>,
    /// Samples held back (placed before their predecessor) and samples the estimator refused
    /// (times not increasing, non-finite); refused ones are still measured.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub held: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub refused: Option<u64>,
    /// What the clock's samples did: why a clock has not converged ("0 s of motion": all still,
    /// without a reference, or gated). Online sensors only.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub samples: Option<ClockSamples>,
    /// Online, read from more than one stream (`clock_via` with other shaft coils, `clock_axis`):
    /// what each says on its own (the offset above is theirs together).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub streams: Option<Vec<ClockStream>>,
    /// The sensor's bias against the reference at the current tip position (mm): the local EM
    /// field distortion plus the registration error. Online sensors only.
    #[serde(skip)]
    pub bias_mm: Option<[f64; 3]>,
}

/// One stream of an online clock: its name (the sensor's, "… via COIL", "… axis") and its own
/// estimate.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ClockStream {
    pub name: String,
    pub offset_ms: f64,
    pub offset_sd_ms: f64,
    pub converged: bool,
    pub motion_s: f64,
}

/// How an online clock's samples went (tiptrack_core::clock_estimation::Counts).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ClockSamples {
    /// Moving: the offset learned from it.
    pub moving: u64,
    /// The reference was still: only the bias learned.
    pub still: u64,
    /// No reference state at its time (reference occluded, too sparse, or not yet started).
    pub no_reference: u64,
    /// Outliers (NIS above the gate), and restarts of the bias after a run of them.
    pub gated: u64,
    pub resets: u64,
}

/// The clock settings of an online sensor's filter: its offset prior (`clock_offset_ms` ±
/// `clock_offset_sd_ms`, default 0 ± 100 ms); an EM one's bias walks in time (moving metal)
/// and the field bends over the instrument's reach (as tuned on or-hard,
/// crates/tiptrack-eval/tests/clock_or_hard.rs); an ultrasound one's is a calibration error.
fn filter_for(s: &SensorConfig) -> OffsetFilterConfig {
    let kind = s.kind;
    let mut f = OffsetFilterConfig {
        prior_offset_ms: s.clock_offset_ms.unwrap_or(0.0),
        prior_offset_sd_ms: s.clock_offset_sd_ms.unwrap_or(DEFAULT_CLOCK_OFFSET_SD_MS),
        ..OffsetFilterConfig::default()
    };
    if kind == SensorKind::Em {
        // The bias starts where 3 residuals agree (the default anchor_run) for EM too: on
        // or-ndi-rates the EM clock's offset NEES 2.68 → 1.01 and drift NEES 9.06 → 1.20 (50 runs).
        // It once cost `tiptrack` the tip on seed 234 (a 22° bend, the marker seen): that was the
        // distortion map's change alarm growing the map past its prior (map_kf.rs `inflate`), since
        // fixed; now tiptrack 1.713 → 1.690 mm there, and no worse on 9 other rooms.
        f.bias_rw_mm = 0.1;
        f.prior_gradient_sd = 0.3;
        f.gradient_rw_per_sqrt_mm = 0.005;
    }
    if kind == SensorKind::Acoustic {
        // Read from the epoch's own multilateration (the transducer is at the tip): its bias is
        // the beacons' registration and the scale's residual, constant; its gradient the scale
        // (the speed of sound, 1-2 %). As for ultrasound: no anchor, no walks.
        f.anchor_run = 0;
        f.prior_bias_sd_mm = 1.0;
        f.bias_rw_mm = 0.0;
        f.prior_gradient_sd = 0.02;
        f.gradient_rw_per_sqrt_mm = 0.0;
        f.adaptive_nis_s = 0.0;
    }
    if kind == SensorKind::Us {
        // In the probe's frame the bias is the image-to-probe calibration error (datasheet 1 mm
        // per axis; twice that for the reference tool's own calibration), not a field of unknown
        // size: it starts at 0 with that prior instead of at the first agreeing residuals. Anchored,
        // the bias of a wrong offset hypothesis (or of clutter: ~3 % of frames, 20–40 mm off)
        // absorbed its error, and the clock ended 100–250 ms off with a σ of 10–40 ms (offset
        // NEES 25 on `ultrasound`, 20 runs).
        f.anchor_run = 0;
        f.prior_bias_sd_mm = 2.0 * datasheet::US_CALIBRATION_SD_MM;
        // Constant, and its gradient the image's scale error (speed of sound, 1–2 %): no walks,
        // and no widening of them on large NIS, which here is clutter, not a field that moves.
        f.bias_rw_mm = 0.0;
        f.prior_gradient_sd = 0.02;
        f.gradient_rw_per_sqrt_mm = 0.0;
        f.adaptive_nis_s = 0.0;
    }
    f
}

/// An online sensor's clock read from another tool of its tracker (`clock_via`).
struct Via {
    group: usize,
    /// The via tool's origin in Reference from the clock reference's pose
    /// (TrackerToReference · ToolToTracker · offset).
    on_reference: Geometry,
    /// The via tool's origin in Reference from its own pose (this sensor's TrackerToReference).
    origin: Geometry,
    r: Matrix<3, 3>,
}

impl Via {
    /// The stream of a tool at `offset` (mm) in the clock reference's tool frame, read through
    /// `tool`'s tracker: a new group, its reference stream's σ appended to `reference_r`.
    fn new(reference: &Geometry, tool: &Geometry, offset: [f64; 3], reference_r: &mut Vec<Matrix<3, 3>>) -> Self {
        let on_reference = reference.at(offset);
        let origin = tool.at([0.0; 3]);
        reference_r.push(Matrix::<3, 3>::identity() * on_reference.clock_var());
        Via { group: reference_r.len() - 1, r: Matrix::<3, 3>::identity() * origin.clock_var(), on_reference, origin }
    }
}

/// The lever the coil's axis is read at (mm): its unit vector times this is the stream, so that
/// the offset filter's millimetre settings (still speed, bias walk) keep their meaning (a turn
/// of 1°/s moves it 1.7 mm/s).
const AXIS_LEVER_MM: f64 = 100.0;

/// σ² per axis of an axis stream: both tools' orientation noise over AXIS_LEVER_MM.
fn axis_stream_var(coil: &Geometry, reference: &Geometry) -> f64 {
    AXIS_LEVER_MM.powi(2) * (coil.orientation_var() + reference.orientation_var())
}

/// An online EM sensor's clock read from its coil's axis (`clock_axis`): the coil's z axis in
/// Reference against the reference tool's prediction of it, both times `AXIS_LEVER_MM`. Its
/// errors are the two trackers' orientation noise, not the positions': largely its own, so the
/// two offsets are fused (LiveClocks::link_independent; a distorted field bends the axis where it
/// shifts the position, so not as independent). A hand-eye rotation error δR is exact for the filter's bias
/// model (b = 0, J = δR − I).
struct Axis {
    group: usize,
    /// Its entry in the live clocks.
    entry: usize,
    /// The axis × `AXIS_LEVER_MM` in the reference tool's frame and in the coil's, each with the
    /// tool's geometry (its TrackerToReference).
    on_reference: (Geometry, Vector3<f64>),
    coil: (Geometry, Vector3<f64>),
    r: Matrix<3, 3>,
}

impl Axis {
    /// The axis in Reference from a ToolToTracker pose.
    fn stream((tool, axis): &(Geometry, Vector3<f64>), pose: &Mat4) -> Vector<3> {
        Vector::<3>::from(tool.tip(pose).1 * axis)
    }
}

/// An ultrasound sensor's clock read in its probe's frame: the reference tip mapped into the
/// probe at each optical frame, against the detection through the fixed `ImageToProbe`. Read in
/// Reference instead, every offset hypothesis would see the detection through the probe pose of
/// the current guess's time, not its own: with a sweeping probe the wrong guess confirms itself.
struct ProbeClock {
    group: usize,
    /// The latest ProbeToReference (reference time, R, t) and the latest time streamed.
    last_pose: Option<(Nanos, Matrix3<f64>, Vector3<f64>)>,
    streamed: Option<Nanos>,
}

/// How far past its arrival (and the future tolerance) an online sensor's sample may be placed
/// and still be learned from: beyond the offset prior's range (±3σ about its start, 3 × 100 ms by
/// default) and this margin, no offset explains it.
const ONLINE_FUTURE_MARGIN_NS: Nanos = 200_000_000;

/// A probe pose and a reference tip belong to one optical frame when their times are this close.
const SAME_FRAME_NS: Nanos = 1_000_000;

/// Estimator input kept until `flush`: what each sample teaches the live clocks.
#[derive(Debug, Clone, Copy)]
enum Lesson {
    Sample { sensor: usize, t_ns: Nanos, z: Vector<3>, r: Matrix<3, 3> },
    Reference { group: usize, sensor: usize, t_ns: Nanos, z: Vector<3> },
    Via { sensor: usize, t_ns: Nanos, z: Vector<3>, r: Matrix<3, 3> },
}

pub(crate) struct SensorClocks {
    /// The clock reference sensor (the online sensors' clocks are read against it).
    reference: Option<usize>,
    /// Learned at the next `flush` (before the next sample is placed, or when the service is
    /// idle after sending the outputs): the clock estimation stays off the sample-to-output path.
    lessons: Vec<Lesson>,
    clocks: Vec<SensorClock>,
    names: Vec<String>,
    /// `None` when no sensor is online (then nothing but fixed offsets is applied).
    live: Option<LiveClocks>,
    via: Vec<Option<Via>>,
    /// Per sensor with a `clock_via`: its other shaft coils, each read against its own reference
    /// stream too (shaft coil index, entry in the live clocks, the stream), linked to the sensor
    /// (LiveClocks::link): one coil near the edge of the field's volume does not decide the clock.
    twins: Vec<Vec<(usize, usize, Via)>>,
    /// Per online EM sensor with a `clock_axis`: its axis stream.
    axis: Vec<Option<Axis>>,
    probe: Vec<Option<ProbeClock>>,
    /// The clock reference's latest tip (reference time, Reference), for the probe streams.
    last_reference_tip: Option<(Nanos, Vector<3>)>,
    last_t_sensor: Vec<Option<Nanos>>,
    fixed: Vec<Clock>,
    /// Per online sensor: how far ahead of its arrival its guess may place a sample
    /// (ONLINE_FUTURE_MARGIN_NS and the range its offset hypotheses cover).
    slack_ns: Vec<Nanos>,
}

impl SensorClocks {
    pub(crate) fn new(config: &EstimatorConfig) -> Result<Self, EstimatorError> {
        let clocks = config.clocks()?;
        let n = config.sensors.len();
        let geometry: Vec<Geometry> = config.sensors.iter().map(SensorConfig::geometry).collect();
        // A sensor's typical tip covariance, and a reference stream's at the point it is read at.
        let r = |i: usize| Matrix::<3, 3>::identity() * geometry[i].clock_var();
        let reference = clocks.iter().find_map(|c| match c {
            SensorClock::Online { reference } => Some(*reference),
            _ => None,
        });
        // Group 0: tips against the reference tip; one more group per clock_via, its stream the
        // reference tool's pose applied to the via tool's offset, with the σ at that point.
        let mut via: Vec<Option<Via>> = (0..n).map(|_| None).collect();
        let mut twins: Vec<Vec<(usize, usize, Via)>> = (0..n).map(|_| Vec::new()).collect();
        let mut probe: Vec<Option<ProbeClock>> = (0..n).map(|_| None).collect();
        let mut axis: Vec<Option<Axis>> = (0..n).map(|_| None).collect();
        let mut reference_r = Vec::new();
        if let Some(k) = reference {
            reference_r.push(r(k));
            for (i, s) in config.sensors.iter().enumerate() {
                if let (Some(offset), SensorClock::Online { .. }) = (s.clock_via_offset_mm, clocks[i]) {
                    via[i] = Some(Via::new(&geometry[k], &geometry[i], offset, &mut reference_r));
                }
            }
            // The other shaft coils of a sensor with a clock_via (same tracker, rigid with the
            // reference tool): one group each.
            for (i, s) in config.sensors.iter().enumerate() {
                if via[i].is_none() {
                    continue;
                }
                for (j, c) in s.shaft_coils.iter().enumerate().filter(|(_, c)| Some(&c.device) != s.clock_via.as_ref()) {
                    let stream = Via::new(&geometry[k], &geometry[i], c.offset_mm, &mut reference_r);
                    let entry = n + twins.iter().map(Vec::len).sum::<usize>();
                    twins[i].push((j, entry, stream));
                }
            }
            // One more group per online EM sensor with a `clock_axis`: its coil's axis against
            // the reference tool's (entries after the twins').
            let mut entry = n + twins.iter().map(Vec::len).sum::<usize>();
            for (i, s) in config.sensors.iter().enumerate() {
                let (Some(a), SensorClock::Online { .. }) = (s.clock_axis, clocks[i]) else { continue };
                let var = axis_stream_var(&geometry[i], &geometry[k]);
                reference_r.push(Matrix::<3, 3>::identity() * var);
                axis[i] = Some(Axis {
                    group: reference_r.len() - 1,
                    entry,
                    on_reference: (geometry[k].clone(), Vector3::from(a) * AXIS_LEVER_MM),
                    coil: (geometry[i].clone(), Vector3::z() * AXIS_LEVER_MM),
                    r: Matrix::<3, 3>::identity() * var,
                });
                entry += 1;
            }
            // One more group per online ultrasound sensor with a probe: the reference tip in the
            // probe, with the probe pose's noise (position, and orientation over a ~100 mm lever).
            for (i, s) in config.sensors.iter().enumerate() {
                if s.kind == SensorKind::Us && s.image_to_probe.is_some() && via[i].is_none() && matches!(clocks[i], SensorClock::Online { .. }) {
                    probe[i] = Some(ProbeClock { group: reference_r.len(), last_pose: None, streamed: None });
                    reference_r.push(Matrix::<3, 3>::identity() * probe_stream_var(&geometry[k]));
                }
            }
        }
        let live = match reference {
            None => None,
            Some(_) => {
                let mut specs: Vec<LiveSensor> = config
                    .sensors
                    .iter()
                    .enumerate()
                    .map(|(i, s)| LiveSensor {
                        name: s.name.clone(),
                        role: match (clocks[i], &via[i]) {
                            (SensorClock::Online { .. }, Some(v)) => LiveRole::Online { group: v.group, feeds: false },
                            (SensorClock::Online { .. }, None) if probe[i].is_some() => {
                                LiveRole::Online { group: probe[i].as_ref().map_or(TIP_GROUP, |p| p.group), feeds: false }
                            }
                            (SensorClock::Online { .. }, None) => LiveRole::Online { group: TIP_GROUP, feeds: true },
                            // Configured sensors other than the reference never reach the live
                            // clocks; their role is only a placeholder.
                            (SensorClock::Configured { .. }, _) => LiveRole::Reference { group: TIP_GROUP },
                        },
                        r: r(i),
                        filter: filter_for(s),
                    })
                    .collect();
                for (i, list) in twins.iter().enumerate() {
                    for (j, _, t) in list {
                        let s = &config.sensors[i];
                        specs.push(LiveSensor {
                            name: format!("{} via {}", s.name, s.shaft_coils[*j].device),
                            role: LiveRole::Online { group: t.group, feeds: false },
                            r: t.r,
                            filter: filter_for(s),
                        });
                    }
                }
                for (i, a) in axis.iter().enumerate() {
                    if let Some(a) = a {
                        let s = &config.sensors[i];
                        specs.push(LiveSensor { name: format!("{} axis", s.name), role: LiveRole::Online { group: a.group, feeds: false }, r: a.r, filter: filter_for(s) });
                    }
                }
                let mut live = LiveClocks::new(&specs, &reference_r).map_err(|e| EstimatorError::config("sensors", e.to_string()))?;
                for (i, list) in twins.iter().enumerate() {
                    for (_, entry, _) in list {
                        live.link(i, *entry);
                    }
                }
                for (i, a) in axis.iter().enumerate() {
                    if let Some(a) = a {
                        live.link_independent(i, a.entry);
                    }
                }
                Some(live)
            }
        };
        let fixed = clocks
            .iter()
            .map(|c| match c {
                SensorClock::Configured { offset_ns, drift, .. } => Clock { offset_ns: *offset_ns, drift: *drift, epoch_ns: 0 },
                SensorClock::Online { .. } => Clock::REFERENCE,
            })
            .collect();
        Ok(SensorClocks {
            reference,
            lessons: Vec::new(),
            names: config.sensors.iter().map(|s| s.name.clone()).collect(),
            last_t_sensor: vec![None; n],
            clocks,
            live,
            via,
            twins,
            axis,
            probe,
            last_reference_tip: None,
            fixed,
            slack_ns: config
                .sensors
                .iter()
                .map(|s| {
                    let f = filter_for(s);
                    ONLINE_FUTURE_MARGIN_NS + (f.bank_range_sd * f.prior_offset_sd_ms * 1e6).round() as Nanos
                })
                .collect(),
        })
    }

    /// `sensor`'s white noise as now measured (`g`, its geometry: estimator.rs finds its jitter
    /// online): the reference streams read from the clock reference's poses, and an online
    /// sensor's axis stream, take it (their covariances are the same formulas as at
    /// construction, over the new figures).
    pub(crate) fn set_noise(&mut self, sensor: usize, g: &Geometry) {
        let Some(live) = self.live.as_mut() else { return };
        let set = |live: &mut LiveClocks, group: usize, var: f64| {
            // A figure that is no covariance cannot come from a measured σ; kept as it was.
            let _ = live.set_reference_r(group, Matrix::<3, 3>::identity() * var);
        };
        if self.reference == Some(sensor) {
            set(live, TIP_GROUP, g.clock_var());
            for v in self.via.iter_mut().flatten().chain(self.twins.iter_mut().flatten().map(|(_, _, v)| v)) {
                v.on_reference.set_white_from(g);
                set(live, v.group, v.on_reference.clock_var());
            }
            for a in self.axis.iter_mut().flatten() {
                a.on_reference.0.set_white_from(g);
                let var = axis_stream_var(&a.coil.0, g);
                a.r = Matrix::<3, 3>::identity() * var;
                set(live, a.group, var);
            }
            for p in self.probe.iter().flatten() {
                set(live, p.group, probe_stream_var(g));
            }
            return;
        }
        if !matches!(self.clocks.get(sensor), Some(SensorClock::Online { .. })) {
            return;
        }
        // (Its via and twin streams are other coils, whose figures stay the configured ones.)
        if let Some(a) = self.axis[sensor].as_mut() {
            a.coil.0.set_white_from(g);
            let var = axis_stream_var(g, &a.on_reference.0);
            a.r = Matrix::<3, 3>::identity() * var;
            set(live, a.group, var);
        }
    }

    /// Sample of `sensor` at its own time `t_sensor_ns`: tool pose `pose` (ToolToTracker), tip
    /// `z` in Reference with covariance `r` (as measured), in arrival order.
    /// A sample that would be placed after `latest_ns` changes nothing (`FromTheFuture`).
    pub(crate) fn place(&mut self, sensor: usize, t_sensor_ns: Nanos, pose: &Mat4, z: &Vector<3>, r: &Matrix<3, 3>, latest_ns: Nanos) -> Placement {
        if let Some(refused) = self.admit(sensor, t_sensor_ns, latest_ns) {
            return refused;
        }
        match (self.clocks[sensor], self.live.as_mut()) {
            (SensorClock::Online { .. }, Some(live)) => {
                self.lessons.push(Lesson::Sample { sensor, t_ns: t_sensor_ns, z: *z, r: *r });
                // The coil's own axis, unless its clock is read from another coil (`via`).
                if let (Some(a), None) = (&self.axis[sensor], &self.via[sensor]) {
                    self.lessons.push(Lesson::Via { sensor: a.entry, t_ns: t_sensor_ns, z: Axis::stream(&a.coil, pose), r: a.r });
                }
                match live.place(sensor, t_sensor_ns, z) {
                    Some((t_ns, timing)) => Placement::At { t_ns, timing: Some(timing) },
                    None => Placement::Held,
                }
            }
            (SensorClock::Configured { reference, .. }, live) => {
                let f = &mut self.fixed[sensor];
                if f.drift != 0.0 && f.epoch_ns == 0 {
                    // A configured drift runs from the sensor's first sample (clock_drift_ppm).
                    f.epoch_ns = t_sensor_ns - f.offset_ns;
                }
                let t_ns = f.to_reference(t_sensor_ns);
                if let (true, Some(_)) = (reference, live) {
                    // The reference streams; a time not after the last one is refused (counted).
                    self.lessons.push(Lesson::Reference { group: TIP_GROUP, sensor, t_ns, z: *z });
                    for v in self.via.iter().flatten().chain(self.twins.iter().flatten().map(|(_, _, v)| v)) {
                        let (p, _) = v.on_reference.tip(pose);
                        self.lessons.push(Lesson::Reference { group: v.group, sensor, t_ns, z: Vector::<3>::from(p) });
                    }
                    for a in self.axis.iter().flatten() {
                        self.lessons.push(Lesson::Reference { group: a.group, sensor, t_ns, z: Axis::stream(&a.on_reference, pose) });
                    }
                    self.last_reference_tip = Some((t_ns, *z));
                    for p in self.probe.iter_mut().flatten() {
                        if let Some(l) = p.stream(sensor, t_ns, z) {
                            self.lessons.push(l);
                        }
                    }
                }
                Placement::At { t_ns, timing: None }
            }
            (SensorClock::Online { .. }, None) => unreachable!("live clocks exist when a sensor is online"),
        }
    }

    /// What `place` and `place_unmeasured` refuse before anything learns (`Some`): the same stamp
    /// again, or a time after `latest_ns`; else the stamp is taken and the lessons so far learned.
    fn admit(&mut self, sensor: usize, t_sensor_ns: Nanos, latest_ns: Nanos) -> Option<Placement> {
        if self.last_t_sensor[sensor] == Some(t_sensor_ns) {
            return Some(Placement::Duplicate);
        }
        // An online clock still learns from a sample its current guess puts a little ahead (its
        // offset not found yet): only what no offset within its prior range explains is refused.
        let (guess, slack) = match self.clocks[sensor] {
            SensorClock::Online { .. } => (self.guess(sensor, t_sensor_ns), self.slack_ns[sensor]),
            // A configured drift runs from the first sample (set in `place`): before it, none.
            SensorClock::Configured { .. } if self.fixed[sensor].drift != 0.0 && self.fixed[sensor].epoch_ns == 0 => {
                (t_sensor_ns - self.fixed[sensor].offset_ns, 0)
            }
            SensorClock::Configured { .. } => (self.fixed[sensor].to_reference(t_sensor_ns), 0),
        };
        if guess > latest_ns + slack {
            return Some(Placement::FromTheFuture);
        }
        self.last_t_sensor[sensor] = Some(t_sensor_ns);
        self.flush();
        None
    }

    /// A sample of `sensor` that has no position to learn from (an acoustic epoch of fewer than
    /// 4 ranges): placed where the clock puts it now, with its timing covariance at the velocity
    /// of `z` (where the sensor's track is), learning nothing; refused as `place` refuses.
    pub(crate) fn place_unmeasured(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector<3>, latest_ns: Nanos) -> Placement {
        if let Some(refused) = self.admit(sensor, t_sensor_ns, latest_ns) {
            return refused;
        }
        match (self.clocks[sensor], self.live.as_mut()) {
            (SensorClock::Online { .. }, Some(live)) => match live.place(sensor, t_sensor_ns, z) {
                Some((t_ns, timing)) => Placement::At { t_ns, timing: Some(timing) },
                None => Placement::Held,
            },
            _ => Placement::At { t_ns: self.fixed[sensor].to_reference(t_sensor_ns), timing: None },
        }
    }

    /// ProbeToReference of ultrasound sensor `sensor`'s probe at reference time `t_ns`.
    pub(crate) fn probe_pose(&mut self, sensor: usize, t_ns: Nanos, r: &Matrix3<f64>, t: &Vector3<f64>) {
        let Some(p) = self.probe[sensor].as_mut() else { return };
        p.last_pose = Some((t_ns, *r, *t));
        if let Some((t_ref, z)) = self.last_reference_tip {
            let reference = self.clocks.iter().position(|c| matches!(c, SensorClock::Configured { reference: true, .. })).unwrap_or(0);
            if let Some(l) = p.stream(reference, t_ref, &z) {
                self.lessons.push(l);
            }
        }
    }

    /// An ultrasound detection of `sensor` (its own clock) in its probe's frame, covariance `r`:
    /// what its clock learns from (the probe group's stream is the reference tip in the probe).
    pub(crate) fn detection_in_probe(&mut self, sensor: usize, t_sensor_ns: Nanos, z: &Vector3<f64>, r: &Matrix3<f64>) {
        if self.probe[sensor].is_some() && self.live.is_some() {
            self.lessons.push(Lesson::Via { sensor, t_ns: t_sensor_ns, z: Vector::<3>::from(*z), r: Matrix::<3, 3>::from(*r) });
        }
    }

    /// A pose of shaft coil `index` of `sensor` (its own clock): informs the clock through that
    /// coil's stream, if it has one.
    pub(crate) fn shaft_coil(&mut self, sensor: usize, index: usize, t_sensor_ns: Nanos, pose: &Mat4) {
        if self.live.is_none() {
            return;
        }
        if let Some((_, entry, t)) = self.twins[sensor].iter().find(|(j, _, _)| *j == index) {
            let (p, _) = t.origin.tip(pose);
            self.lessons.push(Lesson::Via { sensor: *entry, t_ns: t_sensor_ns, z: Vector::<3>::from(p), r: t.r });
        }
    }

    /// A pose of `sensor`'s `clock_via` tool (its own clock): informs the clock only.
    pub(crate) fn via(&mut self, sensor: usize, t_sensor_ns: Nanos, pose: &Mat4) {
        if let (Some(v), Some(_)) = (&self.via[sensor], self.live.as_ref()) {
            let (p, _) = v.origin.tip(pose);
            self.lessons.push(Lesson::Via { sensor, t_ns: t_sensor_ns, z: Vector::<3>::from(p), r: v.r });
            if let Some(a) = &self.axis[sensor] {
                self.lessons.push(Lesson::Via { sensor: a.entry, t_ns: t_sensor_ns, z: Axis::stream(&a.coil, pose), r: a.r });
            }
        }
    }

    /// Teaches the live clocks what the samples placed since the last flush carry, in order.
    pub(crate) fn flush(&mut self) {
        let Some(live) = self.live.as_mut() else { return };
        for l in self.lessons.drain(..) {
            match l {
                Lesson::Sample { sensor, t_ns, z, r } => live.learn(sensor, t_ns, &z, &r),
                Lesson::Reference { group, sensor, t_ns, z } => live.reference(group, sensor, t_ns, &z),
                Lesson::Via { sensor, t_ns, z, r } => live.observe(sensor, t_ns, &z, &r),
            }
        }
    }

    /// Where a sample of `sensor` stamped `t_sensor_ns` would be placed now, without placing it
    /// (an ultrasound image's time, to look up the probe pose at).
    pub(crate) fn guess(&self, sensor: usize, t_sensor_ns: Nanos) -> Nanos {
        match (self.clocks[sensor], self.live.as_ref()) {
            (SensorClock::Online { .. }, Some(live)) => live.guess(sensor, t_sensor_ns),
            _ => self.fixed[sensor].to_reference(t_sensor_ns),
        }
    }

    /// Samples of `sensor` held back by the live clocks.
    pub(crate) fn held(&self, sensor: usize) -> u64 {
        self.live.as_ref().map_or(0, |l| l.held[sensor])
    }

    /// σ of `sensor`'s clock offset now, s (0 for a configured clock): `status().offset_sd_ms`
    /// without building the status (it is read at every sample of a corrected EM sensor).
    pub(crate) fn offset_sd_s(&self, sensor: usize) -> f64 {
        match self.clocks[sensor] {
            SensorClock::Configured { .. } => 0.0,
            SensorClock::Online { .. } => self.live.as_ref().and_then(|l| l.estimate(sensor)).map_or(0.0, |e| e.offset_sd_ns * 1e-6 * 1e-3),
        }
    }

    pub(crate) fn status(&self, sensor: usize) -> ClockStatus {
        let configured = |offset_ns: i64| ClockStatus {
            source: "configured",
            reference: None,
            offset_ms: offset_ns as f64 * 1e-6,
            offset_sd_ms: None,
            drift_ppm: None,
            drift_sd_ppm: None,
            converged: None,
            motion_s: None,
            converged_after_motion_s: None,
            at_ns: None,
            held: None,
            refused: self.live.as_ref().map(|l| l.refused[sensor]).filter(|&n| n > 0),
            bias_mm: None,
            samples: None,
            streams: None,
        };
        match self.clocks[sensor] {
            SensorClock::Configured { offset_ns, drift, .. } => ClockStatus {
                drift_ppm: (drift != 0.0).then_some(drift * 1e6),
                ..configured(offset_ns)
            },
            SensorClock::Online { reference } => {
                let live = self.live.as_ref().expect("live clocks exist when a sensor is online");
                let e = live.estimate(sensor).expect("an online sensor has an estimate");
                ClockStatus {
                    source: "online",
                    reference: Some(self.names[reference].clone()),
                    offset_ms: e.clock.offset_ns as f64 * 1e-6,
                    offset_sd_ms: Some(e.offset_sd_ns * 1e-6),
                    drift_ppm: Some(e.clock.drift * 1e6),
                    drift_sd_ppm: Some(e.drift_sd * 1e6),
                    converged: Some(e.converged),
                    motion_s: Some(e.motion_s),
                    converged_after_motion_s: e.converged_after_motion_s,
                    at_ns: Some(e.clock.epoch_ns),
                    held: Some(live.held[sensor]),
                    refused: Some(live.refused[sensor]),
                    bias_mm: Some([e.bias_mm[0], e.bias_mm[1], e.bias_mm[2]]),
                    streams: Some(live.streams_of(sensor))
                        .filter(|v| v.len() > 1)
                        .map(|v| v.into_iter().map(|(name, c)| ClockStream { name, offset_ms: c.clock.offset_ns as f64 * 1e-6, offset_sd_ms: c.offset_sd_ns * 1e-6, converged: c.converged, motion_s: c.motion_s }).collect()),
                    samples: Some(ClockSamples {
                        moving: e.counts.updated,
                        still: e.counts.still,
                        no_reference: e.counts.no_reference,
                        gated: e.counts.gated,
                        resets: e.counts.resets,
                    }),
                }
            }
        }
    }
}

impl ProbeClock {
    /// The reference tip `z` at `t_ns` in the probe, if the latest probe pose is of the same
    /// frame and that frame has not been streamed yet.
    fn stream(&mut self, sensor: usize, t_ns: Nanos, z: &Vector<3>) -> Option<Lesson> {
        let (t_p, r, t) = self.last_pose?;
        if (t_p - t_ns).abs() > SAME_FRAME_NS || self.streamed.is_some_and(|s| s >= t_ns) {
            return None;
        }
        self.streamed = Some(t_ns);
        let in_probe = r.transpose() * (Vector3::new(z[0], z[1], z[2]) - t);
        Some(Lesson::Reference { group: self.group, sensor, t_ns, z: Vector::<3>::from(in_probe) })
    }
}
