//! Methods `patent` and `tiptrack`: the EM tip corrected by what a shaft coil shows of the field,
//! then fused as `fused` (issue 12; US 2013/0030286 \[0030\]–\[0039\]; em_distortion/mod.rs "Wiring").
//!
//! Both form, per optical frame k, the patent's WLS bias b̂_k (Eq. 26) of the shaft coil nearest
//! the tip against where the optical pose puts it. Both trackers are mapped into Reference first,
//! so T_OPEM = I and b̂ is in Reference axes.
//! - `patent`: EM2 ← EM2 − b̂ (the latest frame), R ← R_EM + Cov_corrected(b̂) (\[0039\]: the tip
//!   coil takes the shaft coil's bias); Eq. 26's covariance is reported beside it.
//! - `tiptrack`: b̂_k with Cov_corrected → NIS against the map → change detector (inflate / reset
//!   the map's dynamic part) → NIS gate → `SpatioTemporalMap::observe` at the coil's position and
//!   axis. At each EM2 sample the map predicts b and Cov at EM2 (forgetting included): EM2 ← EM2 − b,
//!   R ← R_EM + Cov; bridging alone (no other sensor seen), R ← R_EM scaled to the samples' own
//!   scatter and Cov added once to the output instead (`on_measurement`). EM2 is gated too
//!   (non-finite / outside the volume / jump, then NIS against its own corrected track), every
//!   rejection counted. With the tip coil's `flexible` segment
//!   configured, the bend of the segment is state (deflection.rs): the optical tip is given through
//!   it, and this method keeps its own local track of every sensor, with the tip's process noise
//!   raised by the bend's (the center's model is the trackers').
//!
//! A rigid tool with one EM sensor and no shaft coils (most real recordings: a Polaris marker and
//! one Aurora coil on the same tool) is its own shaft coil: the bias is learned at the EM tip
//! against the optical tip, and applied to the same sensor where the optical is not seen.
//!
//! The uncorrected distortion figure the EM covariance carries (`distortion_sd_mm`) is replaced by
//! the correction's covariance. Not exact: the bias learned from optical frames is correlated with
//! the optical track (fusion-math.md §1.2); the map spreads each frame's weight over its memory
//! (~1/frames), so the center here fuses the corrected EM track as independent of the optical one.

use std::collections::VecDeque;

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use tiptrack_core::em_distortion::{
    patent_bias, ChangeConfig, ChangeDecision, ChangeDetector, EmSample, Gate, GateConfig, MapConfig, OpticalFix, PatentBias, Pose,
    RejectionCounts, SpatioTemporalMap,
};
use tiptrack_core::fusion::{FusionCenter, FusionCenterConfig, Method as Fusion, Rejection};
use tiptrack_core::local_tracker::{LocalTrack, LocalTracker, LocalTrackerConfig};
use std::sync::Arc;

use tiptrack_core::models::{QSchedule, ScheduledVelocity};
use tiptrack_core::time::seconds;
use tiptrack_core::{Matrix, Nanos, Vector};

use crate::config::{EstimatorConfig, Mat4, SensorConfig, SensorKind};
use crate::datasheet;
use crate::deflection::{tip_process_noise, Deflection, DeflectionStatus, TipAxis};
use crate::error::EstimatorError;
use crate::geometry::{translation_of, Geometry};
use crate::method::Method;
use crate::noise_jitter::SensorJitter;

/// Longest optical interval the patent's velocity compensation (Eq. 9–10) is used over: beyond
/// ~0.1 s a hand-held instrument's motion is no longer linear (and a gap is an occlusion).
const MAX_OPTICAL_GAP_NS: Nanos = 100_000_000;
/// Optical fixes kept per coil while its EM samples are on their way (EM arrives later).
const MAX_FIXES: usize = 16;
/// EM samples kept while there is no optical interval to put them in.
const MAX_PENDING: usize = 64;
/// Frames whose biases set the map's prior σ_p (~2 s at 60 Hz).
const PRIOR_FRAMES: u64 = 120;
/// Weight of a sample in the EM's running noise scale (~10 samples, a quarter second at 40 Hz).
const NOISE_WEIGHT: f64 = 0.1;
/// The coil index of a rigid tool's own EM sensor (no shaft coils): its samples are the coil's.
pub(crate) const SELF_COIL: usize = usize::MAX;

/// What one correcting method knows (reported in the status).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct EmCorrectionStatus {
    pub method: &'static str,
    /// The em sensor it corrects (its name).
    pub sensor: String,
    /// The shaft coil used (its device).
    pub coil: String,
    /// Optical frames that gave a bias (Eq. 26).
    pub frames: u64,
    /// The latest per-frame bias, mm (Reference axes), with Eq. 26's covariance and the corrected one.
    pub bias_mm: Option<[f64; 3]>,
    pub cov_eq26: Option<[[f64; 3]; 3]>,
    pub cov_corrected: Option<[[f64; 3]; 3]>,
    /// `tiptrack`: the shaft coil's gate and the tip coil's gate (accepted, then rejections by reason).
    pub coil_gate: GateCounts,
    pub tip_gate: GateCounts,
    /// `tiptrack`: change alarms (inflate, reset) of the detector on the map's innovations.
    pub inflations: u64,
    pub resets: u64,
    pub map_points: usize,
    /// `tiptrack` with shaft coils: tip coil samples its own map learned from (against the optical
    /// tip, the tip straight), and that map's size.
    pub tip_learned: u64,
    pub tip_map_points: usize,
    /// Tip coil samples corrected and given to its track.
    pub corrected: u64,
    /// The correction applied to the tip coil's latest sample (mm, Reference axes) and its
    /// covariance: the bias estimate there and how sure of it the method is.
    pub tip_bias_mm: Option<[f64; 3]>,
    pub tip_bias_cov: Option<[[f64; 3]; 3]>,
    /// Reference time of the latest change alarm (a distorter appeared or moved).
    pub last_change_ns: Option<Nanos>,
    /// `tiptrack` with a `flexible` segment configured: the bend of the segment (deflection.rs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deflection: Option<DeflectionStatus>,
    /// The shaft coil's white noise found from its poses (noise_jitter.rs).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub coil_noise: Option<crate::noise_jitter::NoiseStatus>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct GateCounts {
    /// Samples are tested against the field generator's volume (false: the first ones were all
    /// outside it, the sensor's frame is not the generator's, and the test was dropped).
    pub volume_checked: bool,
    pub accepted: u64,
    pub non_finite: u64,
    pub outside_volume: u64,
    pub jump: u64,
    pub nis: u64,
}

impl GateCounts {
    pub fn rejected(&self) -> u64 {
        self.non_finite + self.outside_volume + self.jump + self.nis
    }
}

impl From<RejectionCounts> for GateCounts {
    fn from(c: RejectionCounts) -> Self {
        GateCounts { volume_checked: true, accepted: c.accepted, non_finite: c.non_finite, outside_volume: c.outside_volume, jump: c.jump, nis: c.nis }
    }
}

/// The shaft coil a method learns from.
struct Coil {
    index: usize,
    device: String,
    /// The optical tool with its point of interest at the coil: p̂_o and R_OP (lever arm included).
    optical: Geometry,
    fixes: VecDeque<OpticalFix>,
    /// EM samples (Reference) not yet in a processed optical interval, with the coil axis.
    pending: Vec<(EmSample, Vector3<f64>)>,
    gate: Gate,
}

pub(crate) struct EmCorrection {
    pub(crate) method: Method,
    sensor_name: String,
    last_tip_bias: Option<(Vector3<f64>, Matrix3<f64>)>,
    last_change_ns: Option<Nanos>,
    pub(crate) em: usize,
    pub(crate) optical: usize,
    coil: Coil,
    /// The EM sensor's tool with its point at the coil origin (a coil's position in Reference).
    em_origin: Geometry,
    /// R_EM of a shaft coil (6-DoF, datasheet), and its orientation σ² (rad², with the allowance
    /// for a distorted field's turn of the axis).
    r_coil: Matrix3<f64>,
    coil_orientation_var: f64,
    /// A shaft coil's white noise found from its poses (noise_jitter.rs; `None`: a rigid tool's
    /// own coil, whose figures the estimator finds as its sensor's).
    coil_jitter: Option<SensorJitter>,
    /// σ² of the uncorrected distortion the EM covariance carries (replaced by the correction's).
    distortion_var: f64,
    latest: Option<PatentBias>,
    frames: u64,
    map: SpatioTemporalMap,
    prior_frames: u64,
    prior_sum: f64,
    /// The first frames' biases, learned again by the map built when they set its prior.
    prior_biases: Vec<(PatentBias, Vector3<f64>, Vector3<f64>)>,
    /// The map's predicted covariance against its innovations (`VarScale`).
    map_scale: VarScale,
    change: ChangeDetector,
    inflations: u64,
    resets: u64,
    tip_gate: Gate,
    corrected: u64,
    tracker_config: LocalTrackerConfig,
    tracker_gate: tiptrack_core::local_tracker::GateConfig,
    tracker: LocalTracker<6>,
    in_center: bool,
    /// The EM's noise over the datasheet's as its samples show it (`observe_noise`).
    noise_scale: f64,
    /// σ² (s²) of the EM clock's offset at its latest sample (0 for a configured clock).
    timing_var: f64,
    center: FusionCenter<6>,
    /// The estimator's shared q schedule, with the bend's process noise added (deflection.rs)
    /// weighted by `bend_weight`.
    model: ScheduledVelocity,
    /// With a bend state: the bending mode's probability per block of reference time, decided
    /// (`decide_bend`) before any filter here predicts into the block, as the q schedule is.
    bend_weight: Option<Arc<QSchedule>>,
    /// `tiptrack` with a `flexible` segment: the bend as state, and the optical tool's own track of
    /// the tip through the bend (it replaces the rigid optical track in this method's center).
    bend: Option<Bend>,
    /// `tiptrack` with shaft coils: the tip coil's own map (TipMap).
    tip_map: Option<TipMap>,
    /// Per sensor: arrival time of the latest track this method's center took. A sensor whose
    /// samples reach the shared tracker but not this method's (its gates refused them) is live for
    /// the others, not here: its track in this center is coasting.
    fed_arrival: Vec<Option<Nanos>>,
    /// Per sensor: its stale timeout (ns).
    stale_ns: Vec<Nanos>,
}

/// The tip coil's own distortion map, learned from its samples against the optical tip while the
/// tip is straight (the optical then shows where the tip coil is). The shaft coil's map knows the
/// field where the shaft has been; the tip goes deeper, where it may never have been: when the
/// optical is lost there, only the tip coil's own past says what the field is. Its calibration
/// error (EM2ToStylus, the tip offset) is learned with it. At a tip sample the two maps' say is
/// combined (`combine`).
struct TipMap {
    map: SpatioTemporalMap,
    /// The optical tip (straight) at the optical frames, for the tip coil's samples to meet.
    fixes: VecDeque<OpticalFix>,
    geometry: Geometry,
    /// Straight tip coil samples waiting for the optical frame after them: (t, coil position,
    /// axis, the sample's tip, its noise and timing covariance).
    pending: VecDeque<(Nanos, Vector3<f64>, Vector3<f64>, Vector3<f64>, Matrix3<f64>)>,
    gate: Gate,
    learned: u64,
}

/// The tip coil's bias from its own map (b_t, P_t) and the shaft coil's map at the tip coil
/// (b_s, P_s), both over the same prior N(0, σ_p² I). The shaft map's data alone, information
/// I_s = P_s⁻¹ − σ_p⁻² I with information mean i_s = P_s⁻¹ b_s, says b_s with (I_s⁻¹ + σ_δ² I) of
/// the tip coil's bias: σ_δ² is what the shaft coil's bias misses of the tip coil's at the same
/// place (their calibrations differ; the field turns two coils of different axes differently),
/// taken as the field's own σ_p². Added to the tip map's posterior (Woodbury: (I + σ_δ² I_s)⁻¹ I_s,
/// no inverse of a small I_s): the prior is counted once, the shaft map speaks where the tip coil
/// has not been, and the correction never jumps between the two maps (it took the surer one whole,
/// and the tip's track followed every switch). Measured (docs/results.md, session 17): σ_δ² = 0
/// (the two as independent estimates of one bias), σ_p², 2, 4, 8 σ_p², ∞ (the tip map alone), and
/// a moment estimate from the tip coil's own observations (low: it subtracts the optical's stated
/// covariance, larger than its error); σ_p² was within 1 % of the best on two sets of seeds.
fn combine(tip: (&Vector3<f64>, &Matrix3<f64>), shaft: (&Vector3<f64>, &Matrix3<f64>), prior_var: f64) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let discrepancy_var = prior_var;
    let pt_inv = tip.1.try_inverse()?;
    let ps_inv = shaft.1.try_inverse()?;
    // The data's information, its rounding below zero clipped (a map inflated past its prior).
    let raw = (ps_inv - Matrix3::identity() / prior_var).symmetric_part();
    let eig = raw.symmetric_eigen();
    let i_s = eig.eigenvectors * Matrix3::from_diagonal(&eig.eigenvalues.map(|l| l.max(0.0))) * eig.eigenvectors.transpose();
    let w = (Matrix3::identity() + i_s * discrepancy_var).try_inverse()?;
    let a = (w * i_s).symmetric_part();
    let p = (pt_inv + a).try_inverse()?.symmetric_part();
    let b = p * (pt_inv * tip.0 + w * ps_inv * shaft.0);
    (b.iter().all(|v| v.is_finite())).then_some((b, p))
}

/// Optical tip fixes kept for the tip coil (~0.5 s at 60 Hz: EM arrives tens of ms later).
const MAX_TIP_FIXES: usize = 32;
/// The tip is taken as straight (the optical tip is the tip coil's) below this bend, with the
/// bending mode at most `STRAIGHT_P_BENDING` likely.
const STRAIGHT_THETA_RAD: f64 = 0.035;
const STRAIGHT_P_BENDING: f64 = 0.05;

impl TipMap {
    /// The optical tip at `t` (between the two fixes around it, at most MAX_OPTICAL_GAP_NS apart).
    fn optical_at(&self, t: Nanos) -> Option<OpticalFix> {
        let k = self.fixes.partition_point(|f| f.t <= t);
        let (a, b) = (self.fixes.get(k.checked_sub(1)?)?, self.fixes.get(k)?);
        if b.t - a.t > MAX_OPTICAL_GAP_NS {
            return None;
        }
        let w = (t - a.t) as f64 / (b.t - a.t) as f64;
        Some(OpticalFix { t, p: a.p * (1.0 - w) + b.p * w, cov: a.cov * (1.0 - w) + b.cov * w })
    }

    /// The pending samples the optical frames now reach, into the map (gated against it).
    fn learn(&mut self) {
        let Some(newest) = self.fixes.back().map(|f| f.t) else { return };
        while let Some(&(t, pos, axis, z, cov)) = self.pending.front().filter(|p| p.0 <= newest) {
            self.pending.pop_front();
            let Some(o) = self.optical_at(t) else { continue };
            let (y, cov) = (z - o.p, cov + o.cov);
            let at = self.map.prepare(t, &pos, &axis);
            let pred = self.map.predicted(&at);
            if self.gate.check_nis(&(y - pred.b), &(pred.cov + cov)).is_ok() && self.map.update(at, &y, &cov) {
                self.learned += 1;
            }
        }
    }
}

/// The bend, and this method's own local tracks of the other sensors: their process noise is the
/// method's (the bend's added), which the center's model must share.
struct Bend {
    state: Deflection,
    /// Per sensor (not the tip coil's, which has `tracker`): its tracker, and whether the center
    /// holds its track.
    tracks: Vec<Option<(LocalTracker<6>, bool)>>,
    configs: Vec<LocalTrackerConfig>,
    gates: Vec<tiptrack_core::local_tracker::GateConfig>,
}

impl Bend {
    /// A measurement of `sensor` to its own tracker, the track to the center; a refused first
    /// track restarts the tracker (as the shared trackers are).
    /// Whether the center took the track.
    fn feed(&mut self, sensor: usize, t_ns: Nanos, arrival_ns: Nanos, z: &Vector3<f64>, r: &Matrix<3, 3>, center: &mut FusionCenter<6>, model: &ScheduledVelocity) -> bool {
        let Some((tracker, in_center)) = self.tracks.get_mut(sensor).and_then(Option::as_mut) else { return false };
        let Ok(track) = tracker.update(t_ns, &Vector::<3>::from(*z), Some(r)) else { return false };
        match center.on_track(sensor, &track, arrival_ns) {
            Ok(_) => {
                *in_center = true;
                true
            }
            Err(e) => {
                let first = track.update.is_none() || matches!(e, Rejection::NotInitialised { .. });
                if first && !*in_center {
                    if let Ok(t) = LocalTracker::with_gate(self.configs[sensor].clone(), self.gates[sensor], Box::new(model.clone())) {
                        *tracker = t;
                    }
                }
                false
            }
        }
    }
}

/// Weight of a frame in the map's covariance scale (~400 frames: 7–20 s at 60–20 Hz).
const SCALE_WEIGHT: f64 = 1.0 / 400.0;
/// The scale's bounds: the map's covariance is never taken below a tenth of what it states, nor
/// above four times.
const SCALE_BOUNDS: (f64, f64) = (0.1, 4.0);

/// The map's stated covariance P against what it misses: E[ν'ν] = a tr P + c tr C at each frame
/// (ν the frame's bias minus the map's prediction there before learning it, C the frame's own
/// stated covariance), a and c by least squares weighted by 1/(tr P + tr C)² (ν'ν's variance
/// goes as its expectation squared), exponentially forgotten: frames near where the map has
/// learned (small P) say c, those it predicts from afar say a. The map's prior σ_p is a
/// datasheet's or the first frames' figure: a field smoother than the kernel's shortest scale is
/// known better than P says, and where the tool bridges a dropout on the map alone P is its
/// covariance.
#[derive(Debug, Clone, Copy, Default)]
struct VarScale {
    /// Σ w [P², PC, C², P y, C y] with y = ν'ν.
    s: [f64; 5],
    weight: f64,
}

impl VarScale {
    fn push(&mut self, nu: &Vector3<f64>, p: &Matrix3<f64>, c: &Matrix3<f64>) {
        let (tp, tc, y) = (p.trace(), c.trace(), nu.norm_squared());
        let w = (tp + tc).powi(-2);
        if !(w.is_finite() && y.is_finite()) {
            return;
        }
        let keep = 1.0 - SCALE_WEIGHT;
        for (acc, v) in self.s.iter_mut().zip([tp * tp, tp * tc, tc * tc, tp * y, tc * y]) {
            *acc = keep * *acc + w * v;
        }
        self.weight = keep * self.weight + 1.0;
    }

    /// a, or 1 before a hundred frames (or while P and C cannot be told apart).
    fn factor(&self) -> f64 {
        let [pp, pc, cc, py, cy] = self.s;
        let det = pp * cc - pc * pc;
        if self.weight < 100.0 || det <= 1e-9 * pp * cc {
            return 1.0;
        }
        let a = (cc * py - pc * cy) / det;
        if a.is_finite() { a.clamp(SCALE_BOUNDS.0, SCALE_BOUNDS.1) } else { 1.0 }
    }
}

/// A measurement's covariances as the estimator placed it: `r` (noise, distortion allowance,
/// and the clock's timing term v v' σ_t² of an online clock), `white` (the sample-to-sample
/// part: geometry.rs `white_covariance`), and the clock's σ_t (s).
pub(crate) struct Noise<'a> {
    pub r: &'a Matrix<3, 3>,
    pub white: &'a Matrix<3, 3>,
    pub timing_sd_s: f64,
}

/// The distortion map of prior σ_p `sigma` (mm). Its kernel is three length scales at once,
/// 16 / 40 / 120 mm: a physics field near a table or a C-arm varies over ~15 mm, a room's smooth
/// polynomial over ~100 mm, and which one a recording has is not known ahead (one of 40 mm left
/// the steep fields unlearned and stated too sure; measured in docs/results.md, session 14). 128
/// inducing points (32 forgot the first part of a workspace a sweep had left; O(M²) a sample).
fn map_config(sigma: f64) -> MapConfig {
    MapConfig { prior_sigma: sigma.max(1e-3), capacity: 128, scales: [0.4, 1.0, 3.0], ..MapConfig::default() }
}

fn arr3(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

impl EmCorrection {
    /// The correction of `method` (`patent` or `tiptrack`) for the first em sensor with shaft coils,
    /// learning from its coil nearest the optical tool's tip; without shaft coils, for the first
    /// em sensor, learning from its own tip (`SELF_COIL`); `None` without an em or optical sensor.
    pub(crate) fn new(
        method: Method,
        config: &EstimatorConfig,
        tracker_config: LocalTrackerConfig,
        geometries: &[Geometry],
        schedule: &Arc<QSchedule>,
    ) -> Result<Option<Self>, EstimatorError> {
        let with_coils = config.sensors.iter().position(|s| s.kind == SensorKind::Em && !s.shaft_coils.is_empty());
        let Some(em) = with_coils.or_else(|| config.sensors.iter().position(|s| s.kind == SensorKind::Em)) else { return Ok(None) };
        let optical = match config.clock_reference_index()? {
            Some(r) if config.sensors[r].kind == SensorKind::Optical => r,
            _ => match config.sensors.iter().position(|s| s.kind == SensorKind::Optical) {
                Some(o) => o,
                None => return Ok(None),
            },
        };
        let tip = Vector3::from(config.sensors[optical].tip_offset_mm);
        let s = &config.sensors[em];
        // (index, device, the coil's point on the optical tool and on its own pose, its noise σ)
        let (index, device, on_optical, em_origin, noise_sd) = match s
            .shaft_coils
            .iter()
            .enumerate()
            .min_by(|a, b| (Vector3::from(a.1.offset_mm) - tip).norm().total_cmp(&(Vector3::from(b.1.offset_mm) - tip).norm()))
        {
            // Shaft coils are 6-DoF sensors (the tip coil may be a 5-DoF one).
            Some((index, c)) => (index, c.device.clone(), geometries[optical].at(c.offset_mm), geometries[em].at([0.0; 3]), datasheet::noise_mm(SensorKind::Em, 6)),
            None => (SELF_COIL, s.device.clone(), geometries[optical].clone(), geometries[em].clone(), s.noise()),
        };
        // A flexible segment's bend needs a real shaft coil (the shaft's pose when the optical is
        // not seen); a rigid tool's own coil has none to carry.
        let flexible = s.flexible.as_ref().filter(|_| method == Method::Tiptrack && index != SELF_COIL);
        // With the bend as state the tip also moves with the segment: its white-acceleration PSD
        // adds the bend's through ∂p/∂u (deflection.rs), weighted by the bending mode's
        // probability (the mixture's noise; before the first decision, the whole of it).
        let bend_weight = flexible.map(|_| Arc::new(QSchedule::new(1.0, crate::motion_noise::BLOCK_NS)));
        let model = match (flexible, &bend_weight) {
            (Some(f), Some(w)) => ScheduledVelocity::with_weight(schedule.clone(), tip_process_noise(f), w.clone()),
            _ => ScheduledVelocity::new(schedule.clone(), 0.0),
        };
        let err = |e: String| EstimatorError::config("sensors", e);
        let n = config.sensors.len();
        let fc = FusionCenterConfig { sensors: n, window_ns: config.reorder_window_ns(), future_tolerance_ns: config.future_tolerance_ns() };
        // The generator's volume in the sensor's frame: configured, else an Aurora planar one's.
        let volume = s.field_volume_mm.map_or(GateConfig::default(), |[lo, hi]| GateConfig { volume_min: lo.into(), volume_max: hi.into(), ..GateConfig::default() });
        let gate = || Gate::new(volume);
        let bend = match flexible {
            Some(f) => {
                let o = &config.sensors[optical];
                let configs: Vec<LocalTrackerConfig> = config.sensors.iter().map(SensorConfig::tracker_config).collect();
                let tracks = (0..n)
                    .map(|i| {
                        (i != em && !matches!(config.sensors[i].kind, SensorKind::Force | SensorKind::Reference))
                            .then(|| LocalTracker::with_gate(configs[i].clone(), config.gate_for(&config.sensors[i]), Box::new(model.clone())).map(|t| (t, false)))
                            .transpose()
                    })
                    .collect::<Result<Vec<_>, _>>()
                    .map_err(|e| err(e.to_string()))?;
                let gates = config.sensors.iter().map(|s| config.gate_for(s)).collect();
                Some(Bend { state: Deflection::new(f, o.tip_offset_mm, &geometries[optical], s.orientation_noise()), tracks, configs, gates })
            }
            None => None,
        };
        // `patent` fuses every corrected sample (Eq. 2–4); `tiptrack` gates them as the shared trackers do.
        let tracker_gate = if method == Method::Tiptrack { config.gate_for(s) } else { tiptrack_core::local_tracker::GateConfig::off() };
        let tip_map = (method == Method::Tiptrack && index != SELF_COIL).then(|| TipMap {
            map: SpatioTemporalMap::new(map_config(s.distortion_sd())),
            fixes: VecDeque::new(),
            pending: VecDeque::new(),
            geometry: geometries[optical].clone(),
            gate: gate(),
            learned: 0,
        });
        Ok(Some(EmCorrection {
            fed_arrival: vec![None; n],
            stale_ns: config.sensors.iter().map(SensorConfig::stale_timeout_ns).collect(),
            tip_map,
            bend,
            bend_weight,
            method,
            sensor_name: s.name.clone(),
            last_tip_bias: None,
            last_change_ns: None,
            em,
            optical,
            coil: Coil {
                index,
                device,
                optical: on_optical,
                fixes: VecDeque::new(),
                pending: Vec::new(),
                gate: gate(),
            },
            em_origin,
            r_coil: Matrix3::identity() * noise_sd.powi(2),
            coil_orientation_var: crate::deflection::axis_var(datasheet::orientation_noise_deg(SensorKind::Em, 6)),
            coil_jitter: (index != SELF_COIL && config.online_noise).then(|| SensorJitter::for_coil(6)),
            distortion_var: s.distortion_sd().powi(2),
            latest: None,
            frames: 0,
            // The map's prior σ_p is the configured uncorrected distortion (datasheet: OR 1–3 mm RMS).
            map: SpatioTemporalMap::new(map_config(s.distortion_sd())),
            prior_frames: 0,
            prior_sum: 0.0,
            prior_biases: Vec::new(),
            map_scale: VarScale::default(),
            change: ChangeDetector::new(ChangeConfig::default()),
            inflations: 0,
            resets: 0,
            tip_gate: gate(),
            corrected: 0,
            tracker: LocalTracker::with_gate(tracker_config.clone(), tracker_gate, Box::new(model.clone())).map_err(|e| err(e.to_string()))?,
            tracker_config,
            tracker_gate,
            in_center: false,
            noise_scale: 1.0,
            timing_var: 0.0,
            center: FusionCenter::new(fc, Box::new(model.clone())).map_err(|e| err(e.to_string()))?,
            model,
        }))
    }

    /// Whether the EM sensor is its own shaft coil (a rigid tool without shaft coils).
    /// The shaft coil's bias of the latest optical frame if it is newer than frame `seen`: (its
    /// time, EM − optical at the coil, its covariance with the EM's distortion allowance).
    pub(crate) fn new_bias(&self, seen: &mut u64) -> Option<(Nanos, Vector3<f64>, Matrix3<f64>)> {
        if self.frames <= *seen {
            return None;
        }
        *seen = self.frames;
        self.latest.map(|b| (b.t, b.b, b.cov_corrected + Matrix3::identity() * self.distortion_var))
    }

    pub(crate) fn learns_from_itself(&self) -> bool {
        self.coil.index == SELF_COIL
    }

    /// A pose of the optical tool on the reference clock: where it puts the coil (Eq. 6).
    /// Sensor `sensor`'s white noise as now measured (`g`: its geometry; estimator.rs finds its
    /// jitter online): the optical's for its fixes, a rigid tool's own coil's for its biases.
    pub(crate) fn set_noise(&mut self, sensor: usize, g: &Geometry) {
        if sensor == self.optical {
            self.coil.optical.set_white_from(g);
            if let Some(tm) = self.tip_map.as_mut() {
                tm.geometry.set_white_from(g);
            }
            if let Some(b) = self.bend.as_mut() {
                b.state.set_optical_noise(g);
            }
        }
        if sensor == self.em && self.coil.index == SELF_COIL {
            self.r_coil = Matrix3::identity() * g.clean_var();
        }
    }

    fn on_optical(&mut self, t_ns: Nanos, matrix: &Mat4) {
        let (p, rotation) = self.coil.optical.tip(matrix);
        let fixes = &mut self.coil.fixes;
        if fixes.back().is_some_and(|f| f.t >= t_ns) {
            return;
        }
        fixes.push_back(OpticalFix { t: t_ns, p, cov: self.coil.optical.covariance(&rotation) });
        if fixes.len() > MAX_FIXES {
            fixes.pop_front();
        }
        if let Some(tm) = self.tip_map.as_mut() {
            let (p, rotation) = tm.geometry.tip(matrix);
            tm.fixes.push_back(OpticalFix { t: t_ns, p, cov: tm.geometry.covariance(&rotation) });
            if tm.fixes.len() > MAX_TIP_FIXES {
                tm.fixes.pop_front();
            }
            tm.learn();
        }
    }

    /// A pose of shaft coil `index` (CoilToEmTracker), `t_ns` on the reference clock with σ
    /// `timing_sd_s` (an online clock's).
    pub(crate) fn on_coil(&mut self, index: usize, t_ns: Nanos, timing_sd_s: f64, matrix: &Mat4) {
        self.decide_bend(t_ns);
        if index != self.coil.index {
            return;
        }
        if self.method == Method::Tiptrack && self.coil.gate.check_sample(t_ns, &translation_of(matrix)).is_err() {
            return; // counted; reaches nothing else
        }
        if let Some(n) = self.coil_jitter.as_mut().and_then(|j| j.push(t_ns, matrix)) {
            self.r_coil = Matrix3::identity() * n.noise_mm.powi(2);
            self.coil_orientation_var = crate::deflection::axis_var(n.orientation_noise_deg);
        }
        // Every optical interval that ended before this sample is complete (EM arrives in order).
        while self.coil.fixes.len() >= 2 && self.coil.fixes[1].t < t_ns {
            let (prev, now) = (self.coil.fixes[0], self.coil.fixes[1]);
            self.coil.fixes.pop_front();
            let inside: Vec<(EmSample, Vector3<f64>)> = self.coil.pending.iter().filter(|(s, _)| s.t > prev.t && s.t <= now.t).copied().collect();
            self.coil.pending.retain(|(s, _)| s.t > now.t);
            if inside.is_empty() || now.t - prev.t > MAX_OPTICAL_GAP_NS {
                continue;
            }
            let samples: Vec<EmSample> = inside.iter().map(|(s, _)| *s).collect();
            // A time error δt of the EM samples moves them by v δt (v: Eq. 9): R_EM + v v' σ_t².
            let v = (now.p - prev.p) / seconds(now.t - prev.t);
            let r_em = self.r_coil + v * v.transpose() * timing_sd_s.powi(2);
            if let Ok(b) = patent_bias(&prev, &now, &Pose::identity(), &samples, &r_em) {
                let (s, axis) = inside[inside.len() - 1];
                self.on_bias(b, &s.z, &axis);
            }
        }
        let (z, rotation) = self.em_origin.tip(matrix);
        let axis: Vector3<f64> = rotation.column(2).into();
        if let Some(b) = self.bend.as_mut() {
            // The shaft's pose from the coil, for when the optical tool is not seen.
            let pred = self.map.predict(t_ns, &z, &axis);
            b.state.on_shaft_coil(t_ns, &(z - pred.b), &rotation, &(self.r_coil + pred.cov), self.coil_orientation_var);
        }
        self.coil.pending.push((EmSample { t: t_ns, z }, axis));
        if self.coil.pending.len() > MAX_PENDING {
            self.coil.pending.remove(0);
        }
    }

    /// One frame's bias b̂_k (Eq. 26) of the coil, seen at `pos` with axis `axis`.
    fn on_bias(&mut self, b: PatentBias, pos: &Vector3<f64>, axis: &Vector3<f64>) {
        self.frames += 1;
        self.latest = Some(b);
        if self.method != Method::Tiptrack {
            return;
        }
        // Empirical Bayes: the map's prior σ_p is the larger of the configured figure and the RMS
        // per axis of the first frames' biases (their own noise taken out), the map built then.
        if self.prior_frames < PRIOR_FRAMES {
            self.prior_frames += 1;
            self.prior_sum += b.b.norm_squared() - b.cov_corrected.trace();
            if self.prior_frames == PRIOR_FRAMES {
                let sigma = (self.prior_sum / (3.0 * PRIOR_FRAMES as f64)).max(self.distortion_var).sqrt();
                self.map = SpatioTemporalMap::new(map_config(sigma));
                if let Some(tm) = self.tip_map.as_mut() {
                    tm.map = SpatioTemporalMap::new(map_config(sigma));
                }
                // What the first frames showed (those the gate let through) is learned again
                // under the prior they set.
                self.map_scale = VarScale::default();
                for (fb, fpos, faxis) in std::mem::take(&mut self.prior_biases) {
                    let at = self.map.prepare(fb.t, &fpos, &faxis);
                    let pred = self.map.predicted(&at);
                    self.map_scale.push(&(fb.b - pred.b), &pred.cov, &fb.cov_corrected);
                    self.map.update(at, &fb.b, &fb.cov_corrected);
                }
            }
        }
        if self.learn(&b, pos, axis) && self.prior_frames < PRIOR_FRAMES {
            self.prior_biases.push((b, *pos, *axis));
        }
    }

    /// The map learns frame bias `b` at `pos`, `axis`: NIS → change detector → gate → update
    /// (whether it did); the innovation scores the map's stated covariance (`map_scale`).
    fn learn(&mut self, b: &PatentBias, pos: &Vector3<f64>, axis: &Vector3<f64>) -> bool {
        let at = self.map.prepare(b.t, pos, axis);
        let Some((nis, _)) = self.map.nis_at(&at, &b.b, &b.cov_corrected) else { return false };
        // Before the NIS gate: persistent rejections are a change of the field, not outliers.
        match self.change.push(nis) {
            ChangeDecision::Inflate { factor } => {
                self.inflations += 1;
                self.last_change_ns = Some(b.t);
                self.map.inflate(factor);
                if let Some(tm) = self.tip_map.as_mut() {
                    tm.map.inflate(factor);
                }
            }
            ChangeDecision::Reset { .. } => {
                self.resets += 1;
                self.last_change_ns = Some(b.t);
                self.map.reset_dynamic();
                if let Some(tm) = self.tip_map.as_mut() {
                    tm.map.reset_dynamic();
                }
            }
            _ => {}
        }
        // The map changed only on an alarm (then `predicted` recomputes); otherwise the NIS's
        // prediction is this one, and the update reuses what it was made of.
        let pred = self.map.predicted(&at);
        let accepted = self.coil.gate.check_nis(&(b.b - pred.b), &(pred.cov + b.cov_corrected)).is_ok();
        if accepted {
            self.map_scale.push(&(b.b - pred.b), &pred.cov, &b.cov_corrected);
            self.map.update(at, &b.b, &b.cov_corrected);
        }
        accepted
    }

    /// A measurement the estimator made of `sensor` (placed at `t_ns`, its covariances `covs`),
    /// with the shared local track it gave; `matrix` the pose as received.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn on_measurement(
        &mut self,
        sensor: usize,
        t_ns: Nanos,
        arrival_ns: Nanos,
        matrix: &Mat4,
        z: &Vector3<f64>,
        covs: &Noise<'_>,
        track: &LocalTrack<6>,
    ) {
        let r = covs.r;
        self.decide_bend(t_ns);
        if sensor == self.optical {
            self.on_optical(t_ns, matrix);
        }
        if sensor != self.em {
            let fed = match self.bend.as_mut() {
                // Its restarts are the shared center's. A range-only track (acoustic) is the
                // shared tracker's whatever the bend: it sees the tip itself.
                None => self.center.on_track(sensor, track, arrival_ns).is_ok(),
                Some(_) if track.linearised.is_some() => self.center.on_track(sensor, track, arrival_ns).is_ok(),
                Some(b) if sensor == self.optical => {
                    // The tip through the bend, from this frame's pose and the bend known now.
                    b.state.on_optical(t_ns, matrix);
                    let (z, r) = b.state.tip(t_ns, matrix);
                    b.feed(sensor, t_ns, arrival_ns, &z, &r, &mut self.center, &self.model)
                }
                Some(b) => b.feed(sensor, t_ns, arrival_ns, z, r, &mut self.center, &self.model),
            };
            if fed {
                self.fed_arrival[sensor] = Some(arrival_ns);
            }
            return;
        }
        let Some((b, cov)) = self.bias_at(t_ns, matrix) else { return };
        let white = covs.white;
        self.timing_var = covs.timing_sd_s.powi(2);
        // The sample's noise and timing (its distortion allowance is what the maps replace).
        let noise = r - Matrix3::identity() * self.distortion_var;
        self.learn_tip(t_ns, matrix, z, &noise);
        self.last_tip_bias = Some((b, cov));
        let zc = Vector::<3>::from(z - b);
        let rc = noise + cov;
        // While another sensor is seen, the map's covariance enters each sample's R: it weighs
        // the corrected EM against that sensor. Bridging alone it must not: the map's error at a
        // place is one bias shared by every sample there, which no filter averages away; taken as
        // white it made the track smooth (late by 2–4 mm in a fast move) and overconfident. The
        // samples are then filtered with their own noise and the map's covariance is added once,
        // to the output (`fuse`). Their own noise as they show it: the datasheet's, scaled to the
        // recent innovations against the track (covariance matching, `observe_noise`): with the
        // datasheet's alone, a cautery burst (10× the noise) was taken as motion (docs/results.md
        // session 14: r12-us, 3 bursts a minute, 1.360 → 1.760 mm; scaled, 1.196).
        // The clock's error is one too: a time error δ moves every sample by v δ, a bias that
        // follows the speed. As white noise on R (v v' σ_t²: 0.3 mm² at 200 mm/s and σ_t = 2.7
        // ms, ten times the coil's jitter) it made the track lag each change of speed by 1–2 mm;
        // it is added to the output with the map's (`fuse`), at the output's velocity.
        self.observe_noise(t_ns, &zc, white);
        let bridging = self.alone(arrival_ns);
        let r_track = if bridging { white * self.noise_scale.max(1.0) } else { rc };
        if let Some(bend) = self.bend.as_mut() {
            // The coil itself (its origin, where the map's bias is), against the shaft at its time.
            let (coil, rotation) = self.em_origin.tip(matrix);
            let base = bend.state.base_at(t_ns);
            bend.state.on_coil(t_ns, base, &(coil - b), &rc, Some(&rotation.column(2).into()));
        }
        // `tiptrack`: the tracker's NIS gate, re-initialised from the sample after a run of gated
        // ones (an outlier is refused, a fast move is followed at once, not coasted through).
        let Ok(track) = self.tracker.update(t_ns, &zc, Some(&r_track)) else { return };
        self.tip_gate.accept();
        self.corrected += 1;
        match self.center.on_track(sensor, &track, arrival_ns) {
            Ok(_) => {
                self.in_center = true;
                self.fed_arrival[sensor] = Some(arrival_ns);
            }
            Err(e) => {
                let first = track.update.is_none() || matches!(e, Rejection::NotInitialised { .. });
                if first && !self.in_center {
                    if let Ok(t) = LocalTracker::with_gate(self.tracker_config.clone(), self.tracker_gate, Box::new(self.model.clone())) {
                        self.tracker = t;
                    }
                }
            }
        }
    }

    /// The tip coil's sample `z` (its tip, Reference; `noise`: its noise and timing covariance,
    /// without the distortion allowance, which is what is being learned) against the optical tip
    /// at its time, into the tip coil's map, while the tip is straight.
    fn learn_tip(&mut self, t_ns: Nanos, matrix: &Mat4, z: &Vector3<f64>, noise: &Matrix3<f64>) {
        let straight = self.bend.as_ref().is_none_or(|b| {
            let (u, pu, p_bending) = b.state.bend_at(t_ns);
            p_bending <= STRAIGHT_P_BENDING && u.norm() + pu.trace().sqrt() <= STRAIGHT_THETA_RAD
        });
        let Some(tm) = self.tip_map.as_mut().filter(|_| straight) else { return };
        let (pos, rotation) = self.em_origin.tip(matrix);
        tm.pending.push_back((t_ns, pos, rotation.column(2).into(), *z, *noise));
        if tm.pending.len() > MAX_PENDING {
            tm.pending.pop_front();
        }
        tm.learn();
    }

    /// The bias at the tip coil and its covariance (Reference), or `None` if the sample is rejected.
    fn bias_at(&mut self, t_ns: Nanos, matrix: &Mat4) -> Option<(Vector3<f64>, Matrix3<f64>)> {
        match self.method {
            Method::Tiptrack => {
                self.tip_gate.check_sample(t_ns, &translation_of(matrix)).ok()?;
                let (pos, rotation) = self.em_origin.tip(matrix);
                let axis: Vector3<f64> = rotation.column(2).into();
                let mut pred = self.map.predict(t_ns, &pos, &axis);
                pred.cov *= self.map_scale.factor();
                let Some(tm) = self.tip_map.as_ref() else { return Some((pred.b, pred.cov)) };
                let own = tm.map.predict(t_ns, &pos, &axis);
                let prior_var = self.map.prior_sigma().powi(2);
                Some(combine((&own.b, &own.cov), (&pred.b, &pred.cov), prior_var).unwrap_or((own.b, own.cov)))
            }
            // The patent: the latest frame's bias as it is; before the first, uncorrected.
            _ => Some(self.latest.map_or((Vector3::zeros(), Matrix3::identity() * self.distortion_var), |b| (b.b, b.cov_corrected))),
        }
    }

    /// Fixes the bend's weight in the tip's process noise for every block up to `t_ns` not
    /// decided yet: the bending mode's probability predicted to `t_ns` from what is known now.
    fn decide_bend(&self, t_ns: Nanos) {
        let (Some(w), Some(b)) = (&self.bend_weight, &self.bend) else { return };
        if w.decided_until_ns().is_some_and(|end| t_ns < end) {
            return;
        }
        w.decide(t_ns, b.state.bend_at(t_ns).2.clamp(0.0, 1.0));
    }

    /// The tip's axis at `t_ns` through the bend state (`tiptrack` with a flexible segment), with
    /// its covariance (deflection.rs `tip_axis`); `None` without a bend state or a base.
    /// Whether the tip is modelled through a bend (a flexible segment).
    pub(crate) fn bends(&self) -> bool {
        self.bend.is_some()
    }

    pub(crate) fn tip_axis(&self, t_ns: Nanos, tool: Option<(&Matrix3<f64>, &Matrix3<f64>)>) -> Option<TipAxis> {
        self.bend.as_ref()?.state.tip_axis(t_ns, tool)
    }

    /// The fused tip at `t_ns` (the `fused` rule over the corrected EM track and the others), with
    /// the sensors used whose latest track reached this center within their stale timeout of `t_ns`;
    /// `None` when there is none (every track here coasting: nothing current is known).
    pub(crate) fn fuse(&mut self, t_ns: Nanos) -> Option<(Vector<6>, Matrix<6, 6>, Vec<usize>)> {
        self.decide_bend(t_ns);
        let mut f = self.center.fuse_with(t_ns, Fusion::Optimal).ok()?;
        let fresh: Vec<usize> = self.center.used_sensors().iter().copied().filter(|&i| self.fresh(i, t_ns)).collect();
        // Bridging: the EM track, alone, was filtered without the map's error (`on_measurement`);
        // it is the tip's bias whole.
        if let Some((_, cov)) = self.last_tip_bias.filter(|_| fresh == [self.em]) {
            let v = f.x.fixed_rows::<3>(3).into_owned();
            let mut block = f.p.fixed_view_mut::<3, 3>(0, 0);
            block += cov + v * v.transpose() * self.timing_var;
        }
        (!fresh.is_empty()).then_some((f.x, f.p, fresh))
    }

    /// Whether `sensor`'s latest track reached this center within its stale timeout of `t_ns`.
    fn fresh(&self, sensor: usize, t_ns: Nanos) -> bool {
        self.fed_arrival[sensor].is_some_and(|a| t_ns - a <= self.stale_ns[sensor])
    }

    /// The EM's noise against its own track, as a multiple of the datasheet's: the innovations'
    /// second moment less the track's own variance (an exponential average over ~10 samples).
    fn observe_noise(&mut self, t_ns: Nanos, z: &Vector<3>, noise: &Matrix3<f64>) {
        let t = self.tracker.config.clock.to_reference(t_ns);
        let Some((x, p)) = self.tracker.predict_to(t) else { return };
        let nu = z - x.fixed_rows::<3>(0);
        // R̂ = E[νν'] − HPH' (Mehra 1972), as a multiple of the datasheet's.
        let scale = (nu.norm_squared() - p.fixed_view::<3, 3>(0, 0).trace()) / noise.trace();
        if scale.is_finite() {
            self.noise_scale += NOISE_WEIGHT * (scale - self.noise_scale);
        }
    }

    /// Whether the corrected EM is the only sensor this center has had within its stale timeout.
    fn alone(&self, t_ns: Nanos) -> bool {
        (0..self.fed_arrival.len()).all(|i| i == self.em || !self.fresh(i, t_ns))
    }

    pub(crate) fn status(&self) -> EmCorrectionStatus {
        EmCorrectionStatus {
            method: self.method.name(),
            sensor: self.sensor_name.clone(),
            coil: self.coil.device.clone(),
            frames: self.frames,
            bias_mm: self.latest.map(|b| b.b.into()),
            cov_eq26: self.latest.map(|b| arr3(&b.cov_eq26)),
            cov_corrected: self.latest.map(|b| arr3(&b.cov_corrected)),
            coil_gate: GateCounts { volume_checked: self.coil.gate.volume_checked(), ..self.coil.gate.counts().into() },
            tip_gate: GateCounts { volume_checked: self.tip_gate.volume_checked(), nis: self.tracker.rejections().gated, ..self.tip_gate.counts().into() },
            inflations: self.inflations,
            resets: self.resets,
            map_points: self.map.len(),
            tip_learned: self.tip_map.as_ref().map_or(0, |t| t.learned),
            tip_map_points: self.tip_map.as_ref().map_or(0, |t| t.map.len()),
            corrected: self.corrected,
            tip_bias_mm: self.last_tip_bias.map(|(b, _)| b.into()),
            tip_bias_cov: self.last_tip_bias.map(|(_, c)| arr3(&c)),
            last_change_ns: self.last_change_ns,
            deflection: self.bend.as_ref().map(|b| b.state.status()),
            coil_noise: self.coil_jitter.as_ref().map(SensorJitter::status),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) -> bool {
        (a - b).abs().max() < tol
    }

    /// Innovations of a map whose covariance is `a` times the stated P, frames of covariance C
    /// stated `c` times too large, P spread as a map's is (small where it has learned, up to its
    /// prior farther off).
    fn scaled(a: f64, c: f64, frames: usize, seed: u64) -> VarScale {
        let mut n = crate::test_normal::Normal(seed);
        let mut s = VarScale::default();
        for _ in 0..frames {
            let p = Matrix3::identity() * (0.01 + 0.5 * n.uniform().powi(3));
            let cv = Matrix3::identity() * (0.05 + 0.1 * n.uniform());
            let nu = n.vec3(1.0) * (a * p[(0, 0)] + cv[(0, 0)] / c).sqrt();
            s.push(&nu, &p, &cv);
        }
        s
    }

    #[test]
    fn the_map_covariance_scale_is_what_its_innovations_show() {
        // Seeds not chosen; the factor's σ over 40 other seeds of this set-up (~400 frames'
        // memory): 0.04, 0.07, 0.12 at a = 0.3, 1, 2, unbiased; each within 4σ or more.
        for (a, c) in [(0.3, 1.0), (0.3, 1.5), (1.0, 1.0), (2.0, 0.8)] {
            let got: Vec<f64> = (0..10).map(|k| scaled(a, c, 3000, 0x51ed_2701 + k).factor()).collect();
            let mean = got.iter().sum::<f64>() / got.len() as f64;
            assert!((mean - a).abs() < 0.1 * a.max(0.5), "a {a} c {c}: {got:?}");
            assert!(got.iter().all(|g| (g - a).abs() < 0.35 * a.max(0.5)), "a {a} c {c}: {got:?}");
        }
        // Told apart from C's scale: with C's stated twice its truth, a C-only fit would take the
        // map for worse than it is.
        let f = scaled(0.3, 2.0, 3000, 7).factor();
        assert!((f - 0.3).abs() < 0.12, "{f}");
    }

    #[test]
    fn the_map_covariance_scale_waits_for_a_hundred_frames_and_stays_bounded() {
        assert_eq!(scaled(0.3, 1.0, 60, 3).factor(), 1.0);
        assert_eq!(scaled(0.001, 1.0, 3000, 3).factor(), SCALE_BOUNDS.0);
        assert_eq!(scaled(50.0, 1.0, 3000, 3).factor(), SCALE_BOUNDS.1);
        // Non-finite innovations are not counted.
        let mut s = scaled(0.3, 1.0, 3000, 3);
        let before = s.factor();
        s.push(&Vector3::new(f64::NAN, 0.0, 0.0), &Matrix3::identity(), &Matrix3::identity());
        assert_eq!(s.factor(), before);
    }

    #[test]
    fn a_shaft_map_that_has_learned_nothing_leaves_the_tip_map_as_it_is() {
        let (bt, pt) = (Vector3::new(0.4, -0.2, 1.1), Matrix3::from_diagonal(&Vector3::new(0.3, 0.5, 0.2)));
        let prior = 2.0;
        let (b, p) = combine((&bt, &pt), (&Vector3::zeros(), &(Matrix3::identity() * prior)), prior).unwrap();
        assert!((b - bt).norm() < 1e-12 && close(&p, &pt, 1e-12), "{b} {p}");
    }

    #[test]
    fn where_the_tip_has_not_been_the_shaft_map_speaks_with_the_discrepancy_added() {
        // The tip map at its prior; the shaft map's data alone says d with covariance C.
        let prior = 1.5;
        let (d, c) = (Vector3::new(1.0, -2.0, 0.5), Matrix3::from_diagonal(&Vector3::new(0.2, 0.4, 0.1)));
        // Its posterior over the prior: P_s = (σ_p⁻² I + C⁻¹)⁻¹, b_s = P_s C⁻¹ d.
        let ps = (Matrix3::identity() / prior + c.try_inverse().unwrap()).try_inverse().unwrap();
        let bs = ps * c.try_inverse().unwrap() * d;
        let (b, p) = combine((&Vector3::zeros(), &(Matrix3::identity() * prior)), (&bs, &ps), prior).unwrap();
        // Expected: the prior with d as a measurement of covariance C + σ_δ² I (σ_δ² = σ_p²).
        let m = c + Matrix3::identity() * prior;
        let pe = (Matrix3::identity() / prior + m.try_inverse().unwrap()).try_inverse().unwrap();
        let be = pe * m.try_inverse().unwrap() * d;
        assert!((b - be).norm() < 1e-9 && close(&p, &pe, 1e-9), "{b} vs {be}; {p} vs {pe}");
        // Surer than the prior, less sure than the shaft map itself.
        assert!(p.trace() < 3.0 * prior && p.trace() > ps.trace());
    }

    #[test]
    fn the_correction_moves_continuously_as_the_shaft_map_grows_surer() {
        // The old rule took the surer map whole: a jump of |b_s − b_t| when the traces crossed.
        let prior = 1.0;
        let (bt, pt) = (Vector3::new(1.5, -0.6, 0.5), Matrix3::identity() * 0.5);
        let bs = Vector3::new(0.2, -0.3, -0.1);
        let mut last: Option<Vector3<f64>> = None;
        for k in 1..=200 {
            let ps = Matrix3::identity() * (prior * (1.0 - k as f64 / 201.0));
            let (b, _) = combine((&bt, &pt), (&bs, &ps), prior).unwrap();
            if let Some(l) = last {
                assert!((b - l).norm() < 0.05, "step {k}: {l} → {b}");
            }
            last = Some(b);
        }
    }
}
