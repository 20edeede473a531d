//! What goes into the estimator and what comes out.

use serde::Serialize;

use crate::config::Mat4;

/// One input of one sensor, as the transport (or a recording) delivered it.
#[derive(Debug, Clone, PartialEq)]
pub enum Sample {
    /// The tool pose `ToolToTracker` as received (not yet mapped to Reference). A position
    /// sensor's position is a pose with the identity rotation.
    Pose { matrix: Mat4 },
    /// The sender marked the tool not valid (PLUS `TransformStatus` other than OK: out of view,
    /// missing, …); `status` is the sender's word for it.
    Invalid { status: String },
    /// A pose of the sensor's `clock_via` tool (ToolToTracker): informs its online clock only.
    ClockVia { matrix: Mat4 },
    /// Ultrasound: the probe pose `ProbeToTracker` (the `probe_device` of the sensor).
    Probe { matrix: Mat4 },
    /// Ultrasound: the tip detected in the image, (x, y) mm in the `Image` frame.
    ImagePoint { xy: [f64; 2] },
    /// EM: a pose (CoilToTracker) of the sensor's shaft coil `index` (its `shaft_coils[index]`).
    ShaftCoil { index: usize, matrix: Mat4 },
    /// Acoustic: one epoch's ranges to the sensor's beacons, mm, in their configured order
    /// (NaN: that beacon did not answer).
    Ranges { mm: Vec<f64> },
}

/// The tip at one output time.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FusedTip {
    pub t_ns: i64,
    /// TipToReference, row-major.
    pub tip_to_reference: Mat4,
    /// Covariance of the tip position in Reference, mm².
    pub position_cov: [[f64; 3]; 3],
    /// Covariance (rad², Reference) of the tip's axis, the z column of `tip_to_reference`, in the
    /// plane across it, when the method estimates the axis (`tiptrack` with a flexible segment:
    /// the shaft's pose through the bend state); `None` where the rotation is a sensor's as it came.
    pub heading_cov: Option<[[f64; 3]; 3]>,
    /// Covariance (rad², Reference) of the rotation of `tip_to_reference` as a rotation vector
    /// (R_true = Exp(δθ) R), when the orientation is tracked (orientation.rs); with
    /// `position_cov` the 6×6 pose covariance, block-diagonal (their cross-covariance is not
    /// modelled). A 5-DoF-only track's roll about the tool's z is unknown: σ = π along it.
    pub rotation_cov: Option<[[f64; 3]; 3]>,
    /// Sensors the estimate rests on (indices into the configuration).
    pub sources: Vec<usize>,
}

/// What the estimator knows about one sensor.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SensorStatus {
    pub sensor: String,
    /// Measurements the estimator used.
    pub updates: u64,
    /// Measurements it refused (time going backwards, non-finite, held back by an online clock,
    /// refused by the fusion center).
    pub rejected: u64,
    /// Same timestamp as the previous sample (PLUS resending an unchanged frame).
    pub duplicates: u64,
    /// Reference time of the last update.
    pub last_update_ns: Option<i64>,
    /// Ultrasound detections with no probe pose within 50 ms of the image (not measured).
    #[serde(skip_serializing_if = "is_zero")]
    pub without_probe_pose: u64,
    /// Ultrasound detections that no live optical or EM track put the tip near (clutter, a
    /// reflector): not measured; included in `rejected`.
    #[serde(skip_serializing_if = "is_zero")]
    pub clutter: u64,
    /// Poses of a sensor mapped through the tracked reference with no reference pose near their
    /// time (the reference out of view): not measured; included in `rejected`.
    #[serde(skip_serializing_if = "is_zero")]
    pub without_reference: u64,
    /// Poses whose rotation is none (|R'R − I| > 1e-3, a reflection, non-finite): refused whole
    /// (the tip through it would be wrong too), never re-orthonormalised; included in `rejected`.
    #[serde(skip_serializing_if = "is_zero")]
    pub not_a_rotation: u64,
    /// Its worst disagreement with another sensor's tip (disagreement.rs): the offset, χ², alarm.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub disagreement: Option<crate::disagreement::DisagreementStatus>,
    /// The tracked reference's own state (the `reference` sensor only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference: Option<crate::reference::ReferenceStatus>,
    /// Sum and count of the local tracker's NIS (3 dof each), for its mean.
    #[serde(skip)]
    pub nis_sum: f64,
    #[serde(skip)]
    pub nis_count: u64,
    /// What the sensor's local tracker refused, by reason, and its re-initialisations after a
    /// run of gated samples (a sensor that jumped); the refusals are included in `rejected`.
    pub tracker: TrackerCounts,
    /// Tracks the fusion center refused, by reason (methods that fuse tracks); included in
    /// `rejected`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub center_rejected: Option<CenterRejections>,
    /// The fusion center's bookkeeping of this sensor's track sequence (methods that fuse tracks).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub center_sequence: Option<CenterSequence>,
    /// An acoustic sensor's scale found and its ranges refused, by reason.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub acoustic: Option<crate::acoustic::AcousticStatus>,
    /// A pose sensor's white noise found online from its samples (noise_jitter.rs), where a
    /// figure was left to the datasheet.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub noise: Option<crate::noise_jitter::NoiseStatus>,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

/// A sensor's local tracker's refusals by reason (tiptrack_core::local_tracker::TrackerRejections),
/// over the session (a tracker restarted by the estimator hands its counts on).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct TrackerCounts {
    /// NIS above the gate (`gate_probability`).
    pub gated: u64,
    /// Re-initialised from the sample that completed a run of `gate_reinit_after` gated ones.
    pub reinitialised: u64,
    pub non_finite: u64,
    pub bad_covariance: u64,
    pub time_went_backwards: u64,
    /// The update itself failed numerically.
    pub numerical: u64,
}

/// How exactly the fusion center holds one sensor's tracks (tiptrack_core::fusion::SensorStatus).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct CenterSequence {
    /// The joint covariance describes its latest track exactly (no fallback in progress).
    pub exact: bool,
    /// Tracks that arrived ahead of an earlier one and were placed exactly once it came.
    pub reordered: u64,
    /// Tracks given up (never arrived in time, or refused): each a real gap in its chain.
    pub gaps: u64,
    /// Explicit fallbacks after a gap (re-initialised, fused by covariance intersection until
    /// exact again).
    pub fallbacks: u64,
}

/// The fusion center's refusals of one sensor's tracks (tiptrack_core::fusion::Rejection).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct CenterRejections {
    /// Older than the reorder window on arrival (`latency_max_ms` too small, or a stall).
    pub too_late: u64,
    /// Stamped after its arrival by more than `future_tolerance_ms` (wrong `clock_offset_ms`).
    pub from_the_future: u64,
    pub out_of_order: u64,
    pub duplicate: u64,
    pub bad_input: u64,
    pub not_initialised: u64,
}

/// One tip measurement as the estimator formed it (kept on request, for the PCRLB).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub sensor: usize,
    /// On the reference clock.
    pub t_ns: i64,
    pub arrival_ns: i64,
    pub z: [f64; 3],
    pub r: [[f64; 3]; 3],
}
