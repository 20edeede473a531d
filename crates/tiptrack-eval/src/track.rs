//! A fused tip track and its file: JSON Lines.
//!
//! Line 1, the header: `{"format": "tiptrack-fused", "version": 1, "method", "scenario", "seed",
//! "rate_hz", "q_mm2_s3", "clocks", "nis": [{"sensor", "count", "mean"}], "rejected", "dropped_us",
//! "clocks_found": [{"sensor", "reference", "epoch_ns", "offset_ms", "offset_sd_ms", "drift_ppm",
//! "drift_sd_ppm", "converged", "motion_s", "bias_mm"}], "clock_held"}` (the last two with `clocks`
//! = "online"; optional).
//! Every other line, one output time: `{"t_ns": int, "tip_mm": [x, y, z], "cov_mm2": [[3], [3], [3]]}`
//! (reference clock, Reference frame, mm and mm²). Numbers are written in shortest round-trip form
//! and read back exactly, so evaluating a written track gives the numbers of the track in memory.

use std::io::{BufRead, Write};

use serde::{Deserialize, Serialize};
use tiptrack_core::{Matrix, Nanos, Vector};

use crate::error::EvalError;

pub const FORMAT: &str = "tiptrack-fused";
pub const VERSION: u32 = 1;

/// Mean NIS of one local tracker over a run (`count` updates; 3 degrees of freedom each).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SensorNis {
    pub sensor: String,
    pub count: u64,
    pub mean: f64,
}

/// A sensor's clock as the online estimation found it at the end of the run: offset t_sensor −
/// t_ref at `epoch_ns` (reference time of the last sample used) against the clock of sensor
/// `reference`, and its drift; with the sensor's bias against the reference there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FoundClock {
    pub sensor: String,
    #[serde(default)]
    pub reference: String,
    #[serde(default)]
    pub epoch_ns: Nanos,
    pub offset_ms: f64,
    pub offset_sd_ms: f64,
    pub drift_ppm: f64,
    pub drift_sd_ppm: f64,
    pub converged: bool,
    pub motion_s: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub converged_after_motion_s: Option<f64>,
    pub bias_mm: [f64; 3],
}

impl FoundClock {
    pub fn new(sensor: &str, reference: &str, e: &tiptrack_core::clock_estimation::ClockEstimate) -> FoundClock {
        FoundClock {
            sensor: sensor.into(),
            reference: reference.into(),
            epoch_ns: e.clock.epoch_ns,
            offset_ms: e.clock.offset_ns as f64 * 1e-6,
            offset_sd_ms: e.offset_sd_ns * 1e-6,
            drift_ppm: e.clock.drift * 1e6,
            drift_sd_ppm: e.drift_sd * 1e6,
            converged: e.converged,
            motion_s: e.motion_s,
            converged_after_motion_s: e.converged_after_motion_s,
            bias_mm: [e.bias_mm[0], e.bias_mm[1], e.bias_mm[2]],
        }
    }
}

/// One method's tip track.
#[derive(Debug, Clone, PartialEq)]
pub struct TipTrack {
    pub method: String,
    pub scenario: String,
    pub seed: u64,
    pub rate_hz: f64,
    pub q_mm2_s3: f64,
    pub clocks: String,
    /// NIS of the local trackers (fusion methods only).
    pub nis: Vec<SensorNis>,
    /// Measurements or tracks refused anywhere in the method (counted, not silent).
    pub rejected: u64,
    /// Ultrasound detections without an arrived probe pose.
    pub dropped_us: u64,
    /// Clocks found online (fusion methods with `clocks` = "online"), and the samples held back.
    pub clocks_found: Vec<FoundClock>,
    pub clock_held: u64,
    pub t_ns: Vec<Nanos>,
    pub tip_mm: Vec<[f64; 3]>,
    pub cov_mm2: Vec<[[f64; 3]; 3]>,
    /// The tip's axis (z of TipToReference, unit), and its covariance (rad²) where the method
    /// estimates it (FusedTip::heading_cov); `None` in tracks written before either was kept.
    pub heading: Vec<Option<[f64; 3]>>,
    pub heading_cov: Vec<Option<[[f64; 3]; 3]>>,
    /// The covariance of TipToReference's rotation vector (rad², FusedTip::rotation_cov) where
    /// the orientation is tracked.
    pub rotation_cov: Vec<Option<[[f64; 3]; 3]>>,
}

#[derive(Serialize, Deserialize)]
struct Header {
    format: String,
    version: u32,
    method: String,
    scenario: String,
    seed: u64,
    rate_hz: f64,
    q_mm2_s3: f64,
    clocks: String,
    nis: Vec<SensorNis>,
    rejected: u64,
    dropped_us: u64,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    clocks_found: Vec<FoundClock>,
    #[serde(default, skip_serializing_if = "is_zero")]
    clock_held: u64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

#[derive(Serialize, Deserialize)]
struct Row {
    t_ns: Nanos,
    tip_mm: [f64; 3],
    cov_mm2: [[f64; 3]; 3],
    #[serde(default, skip_serializing_if = "Option::is_none")]
    heading: Option<[f64; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    heading_cov: Option<[[f64; 3]; 3]>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    rotation_cov: Option<[[f64; 3]; 3]>,
}

impl TipTrack {
    pub fn new(method: &str, scenario: &str, seed: u64, rate_hz: f64, q_mm2_s3: f64, clocks: &str) -> TipTrack {
        TipTrack {
            method: method.into(),
            scenario: scenario.into(),
            seed,
            rate_hz,
            q_mm2_s3,
            clocks: clocks.into(),
            nis: Vec::new(),
            rejected: 0,
            dropped_us: 0,
            clocks_found: Vec::new(),
            clock_held: 0,
            t_ns: Vec::new(),
            tip_mm: Vec::new(),
            cov_mm2: Vec::new(),
            heading: Vec::new(),
            heading_cov: Vec::new(),
            rotation_cov: Vec::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.t_ns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t_ns.is_empty()
    }

    pub fn push(&mut self, t_ns: Nanos, x: &Vector<3>, p: &Matrix<3, 3>) {
        self.t_ns.push(t_ns);
        self.tip_mm.push([x[0], x[1], x[2]]);
        self.cov_mm2.push(std::array::from_fn(|i| std::array::from_fn(|j| p[(i, j)])));
        self.heading.push(None);
        self.heading_cov.push(None);
        self.rotation_cov.push(None);
    }

    /// The last output's tip axis and, where the method estimates them, its covariance and the
    /// rotation's.
    pub fn set_heading(&mut self, axis: [f64; 3], cov: Option<[[f64; 3]; 3]>, rotation_cov: Option<[[f64; 3]; 3]>) {
        if let (Some(h), Some(c), Some(r)) = (self.heading.last_mut(), self.heading_cov.last_mut(), self.rotation_cov.last_mut()) {
            *h = Some(axis);
            *c = cov;
            *r = rotation_cov;
        }
    }

    pub fn write_jsonl(&self, out: &mut impl Write) -> Result<(), EvalError> {
        let json = |e: serde_json::Error| EvalError::Io(std::io::Error::other(e));
        let h = Header {
            format: FORMAT.into(),
            version: VERSION,
            method: self.method.clone(),
            scenario: self.scenario.clone(),
            seed: self.seed,
            rate_hz: self.rate_hz,
            q_mm2_s3: self.q_mm2_s3,
            clocks: self.clocks.clone(),
            nis: self.nis.clone(),
            rejected: self.rejected,
            dropped_us: self.dropped_us,
            clocks_found: self.clocks_found.clone(),
            clock_held: self.clock_held,
        };
        serde_json::to_writer(&mut *out, &h).map_err(json)?;
        out.write_all(b"\n")?;
        for k in 0..self.len() {
            let row = Row { t_ns: self.t_ns[k], tip_mm: self.tip_mm[k], cov_mm2: self.cov_mm2[k], heading: self.heading[k], heading_cov: self.heading_cov[k], rotation_cov: self.rotation_cov[k] };
            serde_json::to_writer(&mut *out, &row).map_err(json)?;
            out.write_all(b"\n")?;
        }
        Ok(())
    }

    pub fn read_jsonl(input: impl BufRead) -> Result<TipTrack, EvalError> {
        let mut lines = input.lines();
        let bad = |line: usize, message: String| EvalError::TrackFile { line, message };
        let first = lines.next().ok_or_else(|| bad(1, "empty file".into()))??;
        let not_fused = || format!("(expected a fused track, format {FORMAT:?} version {VERSION}, as `tiptrack replay` writes)");
        let v: serde_json::Value = serde_json::from_str(&first).map_err(|e| bad(1, format!("{e} {}", not_fused())))?;
        let (format, version) = (v.get("format").and_then(|f| f.as_str()), v.get("version").and_then(|f| f.as_u64()));
        if format != Some(FORMAT) || version != Some(u64::from(VERSION)) {
            return Err(bad(1, format!("format {format:?} version {version:?} {}", not_fused())));
        }
        let h: Header = serde_json::from_value(v).map_err(|e| bad(1, e.to_string()))?;
        let mut t = TipTrack::new(&h.method, &h.scenario, h.seed, h.rate_hz, h.q_mm2_s3, &h.clocks);
        t.nis = h.nis;
        t.rejected = h.rejected;
        t.dropped_us = h.dropped_us;
        t.clocks_found = h.clocks_found;
        t.clock_held = h.clock_held;
        for (k, line) in lines.enumerate() {
            let line = line?;
            if line.trim().is_empty() {
                continue;
            }
            let r: Row = serde_json::from_str(&line).map_err(|e| bad(k + 2, e.to_string()))?;
            if t.t_ns.last().is_some_and(|&last| r.t_ns <= last) {
                return Err(bad(k + 2, format!("t_ns = {} does not increase", r.t_ns)));
            }
            t.t_ns.push(r.t_ns);
            t.tip_mm.push(r.tip_mm);
            t.cov_mm2.push(r.cov_mm2);
            t.heading.push(r.heading);
            t.heading_cov.push(r.heading_cov);
            t.rotation_cov.push(r.rotation_cov);
        }
        Ok(t)
    }
}
