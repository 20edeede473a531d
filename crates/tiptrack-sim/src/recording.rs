//! The recording: every sensor message as it would arrive, plus the ground truth, and its
//! JSON Lines file format (documented in `SCHEMA.md`).
//!
//! Numbers are written by serde_json in shortest round-trip form and read back with its
//! `float_roundtrip` parser, so writing, reading and writing again gives identical bytes and
//! identical values.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{BufRead, Write};

use serde::{Deserialize, Serialize};
use tiptrack_core::Nanos;

use crate::error::SimError;
use crate::frame::Mat4;
use crate::scenario::Scenario;

pub const FORMAT: &str = "tiptrack-recording";
pub const VERSION: u32 = 1;

/// First line of a recording.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Header {
    pub format: String,
    pub version: u32,
    /// The resolved scenario (every default filled in).
    pub scenario: Scenario,
    pub seed: u64,
    /// Fixed transforms known to the estimator, as measured (true value + this session's
    /// calibration error): `EmTrackerToReference`, `ImageToProbe`, and the instrument
    /// calibrations `EM0ToStylus`, `EM1ToStylus`, `TipToStylus`, … (4×4 row-major). The true
    /// ones are in `events.true_frames`.
    pub frames: BTreeMap<String, Mat4>,
    /// What each calibration of `frames` reports of itself: its σ per axis (what a user has from
    /// `tiptrack calibrate …`), not the error this session drew (that is in `events.true_frames`).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub frame_sd: BTreeMap<String, FrameSd>,
    /// The tool definitions of the optical tools, by device (what the tracker's tool file says).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub tools: BTreeMap<String, ToolDefinition>,
    /// Every device in the recording, with the sensor (and so the clock) it belongs to.
    pub devices: Vec<Device>,
    /// What the system knows of each acoustic range device (by device, e.g. `AcousticRanges`):
    /// the beacons as registered and the stated σs. The truth is in `events.acoustic`. Absent when
    /// there are none (older recordings, and the scenarios without acoustic sensors, unchanged).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub acoustic: BTreeMap<String, AcousticSetup>,
    /// The episodes that were realised from the seed (ground truth, for evaluation and plots).
    pub events: Events,
}

/// A calibration's stated uncertainty, 1σ per axis.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FrameSd {
    pub translation_mm: f64,
    pub rotation_deg: f64,
}

/// An optical tool's marker body.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ToolDefinition {
    /// RMS distance of the markers from their centroid, mm.
    pub marker_radius_mm: f64,
}

/// An acoustic range device as the system knows it (its setup and registration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcousticSetup {
    /// The receivers (beacons) in Reference as registered, mm: true + this session's
    /// registration error, in the order of the `ranges_mm` of the device's samples.
    pub beacons_mm: Vec<[f64; 3]>,
    /// The registration's stated σ per axis, mm (not the error drawn).
    pub beacon_sd_mm: f64,
    /// The stated σ of one range, mm.
    pub range_sd_mm: f64,
    /// The speed of sound the system assumes: each range is this × the time of flight.
    pub speed_of_sound_m_s: f64,
    /// The stated relative σ of the true speed about the assumed one (the tissue is not known).
    pub speed_of_sound_rel_sd: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Device {
    pub device: String,
    /// Sensor id: `optical`, `em`, `ultrasound`, `force`, or a position or acoustic sensor's name.
    pub sensor: String,
    #[serde(rename = "type")]
    pub kind: String,
    pub rate_hz: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Events {
    /// Optical occlusions of the instrument's marker body, [start, end) in reference ns.
    pub occlusions_ns: Vec<[Nanos; 2]>,
    pub deflections: Vec<DeflectionEvent>,
    pub contacts: Vec<ContactEvent>,
    /// Presence of each metal object: [appear, disappear] ns.
    pub metal_ns: Vec<[Nanos; 2]>,
    /// The real ImageToProbe (the header's `frames.ImageToProbe` is off by the calibration error).
    #[serde(rename = "ImageToProbe", default, skip_serializing_if = "Option::is_none")]
    pub image_to_probe: Option<Mat4>,
    /// The true value of every transform in the header's `frames` (same names).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub true_frames: BTreeMap<String, Mat4>,
    /// Samples that are wrong poses (optical marker mismatch, EM disturbance), by device.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub outliers: Vec<OutlierEvent>,
    /// EM noise bursts (cautery), [start, end) ns.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub em_bursts_ns: Vec<[Nanos; 2]>,
    /// Cable jerks: a coil slipped along the shaft.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub coil_slips: Vec<SlipEvent>,
    /// Occlusions of the ultrasound probe's markers, [start, end) ns.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub probe_occlusions_ns: Vec<[Nanos; 2]>,
    /// Ultrasound detections that are clutter, not the tip (their `t_true_ns`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub us_false_detections_ns: Vec<Nanos>,
    /// Patient shifts (fulcrum steps): start, end, displacement mm (Reference).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub patient_shifts: Vec<ShiftEvent>,
    /// The truth of each acoustic range device (by device), beside the header's `acoustic`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub acoustic: BTreeMap<String, AcousticTruth>,
}

/// What an acoustic range device's session really was.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AcousticTruth {
    /// The true receiver positions in Reference, mm (same order as the header's).
    pub beacons_mm: Vec<[f64; 3]>,
    /// Assumed / true speed of sound: a range is `range_scale` × the true distance, + noise.
    pub range_scale: f64,
    /// The session's true (path-averaged) speed of sound, m/s.
    pub speed_of_sound_m_s: f64,
    /// Per beacon, the intervals [start, end) ns during which its path was blocked (no range).
    pub blocked_ns: Vec<Vec<[Nanos; 2]>>,
    /// The ranges that were a late arrival (multipath), in sample order.
    pub multipath: Vec<MultipathEvent>,
}

/// One range that was heard by a reflection: `extra_mm` longer than the direct path's range.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MultipathEvent {
    pub t_true_ns: Nanos,
    /// Index into the device's beacons (and into the sample's `ranges_mm`).
    pub beacon: usize,
    pub extra_mm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OutlierEvent {
    pub device: String,
    pub t_true_ns: Nanos,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlipEvent {
    /// `EM0`, `EM1` or `EM2`.
    pub coil: String,
    pub start_ns: Nanos,
    pub end_ns: Nanos,
    /// Along the coil's z (the shaft / arc tangent), mm.
    pub shift_mm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShiftEvent {
    pub start_ns: Nanos,
    pub end_ns: Nanos,
    pub shift_mm: [f64; 3],
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DeflectionEvent {
    pub start_ns: Nanos,
    pub end_ns: Nanos,
    pub angle_deg: f64,
    pub plane_deg: f64,
    /// `contact` (the force sensor feels it) or `steer` (no force).
    #[serde(default = "contact_word")]
    pub cause: String,
}

fn contact_word() -> String {
    "contact".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ContactEvent {
    pub start_ns: Nanos,
    pub end_ns: Nanos,
    pub force_n: f64,
}

/// One message as it arrives from a sensor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    /// Device name as PLUS would send it, e.g. `EM1ToEmTracker`. (`Cow`: the simulator's fixed
    /// names cost no allocation per message; names read from a file are owned.)
    pub device: Cow<'static, str>,
    /// Sensor id (which clock stamped it).
    pub sensor: Cow<'static, str>,
    /// Timestamp on the sensor's own clock.
    pub t_sensor_ns: Nanos,
    /// Arrival on the reference clock.
    pub t_arrival_ns: Nanos,
    /// Ground truth: the reference-clock instant the measurement describes. An estimator must not
    /// read it; it is there to evaluate clock and latency estimation.
    pub t_true_ns: Nanos,
    #[serde(flatten)]
    pub payload: Payload,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Payload {
    /// `device` = AToB; `matrix` 4×4 row-major, mm. `dof` 5: roll about the coil's z is not
    /// measured and is reported as the smallest rotation from z onto the measured axis.
    Pose { matrix: Mat4, dof: u8 },
    /// A position in the frame the device name gives (e.g. `PointToReference`), mm.
    Position { position_mm: [f64; 3] },
    /// Force on the tip in the tip frame, N.
    Force { force_n: [f64; 3] },
    /// Tip detected in the ultrasound image plane: (lateral x, depth y) in mm of the `Image` frame
    /// (elevation is not measured: the tip is somewhere inside the beam slab).
    UsTip { position_mm: [f64; 2] },
    /// Ranges from the tip's transducer to each beacon of an acoustic device (`<Name>Ranges`), mm,
    /// in the order of the header's `acoustic.<device>.beacons_mm`: the time of flight × the
    /// assumed speed of sound. `None` (`null`): that beacon heard nothing (its path was blocked).
    Ranges { ranges_mm: Vec<Option<f64>> },
    /// The device sent no valid value: `status` is PLUS's TransformStatus word (`MISSING`: too
    /// few markers / signal too small; `OUT_OF_VIEW`; `OUT_OF_VOLUME`: the coil left the EM volume).
    Invalid { status: String },
}

/// Ground truth at one instant (reference clock). Instrument-only fields are absent in the
/// point-target scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub t_ns: Nanos,
    pub tip_mm: [f64; 3],
    pub tip_velocity_mm_s: [f64; 3],
    #[serde(rename = "TipToReference", default, skip_serializing_if = "Option::is_none")]
    pub tip_to_reference: Option<Mat4>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub deflection_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub plane_deg: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub in_contact: Option<bool>,
    /// True force on the tip (tip frame), N.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub force_n: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub optical_occluded: Option<bool>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub metal_present: Option<bool>,
    /// True positions of EM0, EM1, EM2 in Reference.
    #[serde(rename = "EM_mm", default, skip_serializing_if = "Option::is_none")]
    pub em_mm: Option<[[f64; 3]; 3]>,
    /// True EM distortion (reported − true, noise excluded) at EM0, EM1, EM2, Reference axes.
    #[serde(rename = "EM_distortion_mm", default, skip_serializing_if = "Option::is_none")]
    pub em_distortion_mm: Option<[[f64; 3]; 3]>,
    #[serde(rename = "ProbeToReference", default, skip_serializing_if = "Option::is_none")]
    pub probe_to_reference: Option<Mat4>,
    /// Signed distance of the tip from the image plane (elevation), mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tip_elevation_mm: Option<f64>,
}

/// A whole simulated session.
#[derive(Debug, Clone, PartialEq)]
pub struct Recording {
    pub header: Header,
    /// Sorted by arrival time.
    pub samples: Vec<Sample>,
    /// Sorted by time.
    pub truth: Vec<Truth>,
}

#[derive(Serialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum LineOut<'a> {
    Sample(&'a Sample),
    Truth(&'a Truth),
}

// One line at a time, moved straight into its vector: the size difference does not matter.
#[allow(clippy::large_enum_variant)]
#[derive(Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
enum LineIn {
    Sample(Sample),
    Truth(Truth),
}

impl Recording {
    /// Messages of one device, in arrival order.
    pub fn samples_of<'a>(&'a self, device: &'a str) -> impl Iterator<Item = &'a Sample> + 'a {
        self.samples.iter().filter(move |s| s.device == device)
    }

    /// Write as JSON Lines: the header, then samples and truth merged in time order (truth at
    /// `t_ns` before samples arriving at the same instant).
    pub fn write_jsonl(&self, out: &mut impl Write) -> Result<(), SimError> {
        let json = |e: serde_json::Error| SimError::Io(std::io::Error::other(e));
        serde_json::to_writer(&mut *out, &self.header).map_err(json)?;
        out.write_all(b"\n")?;
        let (mut i, mut j) = (0, 0);
        while i < self.samples.len() || j < self.truth.len() {
            let truth_next = j < self.truth.len() && (i == self.samples.len() || self.truth[j].t_ns <= self.samples[i].t_arrival_ns);
            let line = if truth_next {
                j += 1;
                LineOut::Truth(&self.truth[j - 1])
            } else {
                i += 1;
                LineOut::Sample(&self.samples[i - 1])
            };
            serde_json::to_writer(&mut *out, &line).map_err(json)?;
            out.write_all(b"\n")?;
        }
        Ok(())
    }

    /// Read a recording written by `write_jsonl` (or by any tool following SCHEMA.md).
    pub fn read_jsonl(input: impl BufRead) -> Result<Recording, SimError> {
        let mut lines = input.lines();
        let first = lines.next().ok_or(SimError::Recording { line: 1, message: "empty file".into() })??;
        let header: Header = serde_json::from_str(&first).map_err(|e| SimError::Recording { line: 1, message: e.to_string() })?;
        if header.format != FORMAT || header.version != VERSION {
            return Err(SimError::Recording {
                line: 1,
                message: format!("format {:?} version {} (expected {FORMAT:?} version {VERSION})", header.format, header.version),
            });
        }
        let mut samples = Vec::new();
        let mut truth = Vec::new();
        for (k, line) in lines.enumerate() {
            let line = line?;
            if line.trim().is_empty() {
                continue;
            }
            match serde_json::from_str::<LineIn>(&line).map_err(|e| SimError::Recording { line: k + 2, message: e.to_string() })? {
                LineIn::Sample(s) => samples.push(s),
                LineIn::Truth(t) => truth.push(t),
            }
        }
        Ok(Recording { header, samples, truth })
    }
}
