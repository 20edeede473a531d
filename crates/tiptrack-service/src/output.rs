//! What Slicer receives: the fused TRANSFORM, its covariance, and status STRINGs, each encoded
//! once per tick in the header versions the connected clients read (clients get version 2 after
//! they have sent one, as PlusServer does). An encoding no client reads is not made: with one
//! version-1 client, the v2 TRANSFORM and its metadata (18 floats formatted) were half the
//! service's work per sample.

use std::sync::Arc;

use serde::Serialize;
use tiptrack_igtl::{Content, Message, StringMessage, Timestamp, Transform};

use crate::engine::SensorReport;
use crate::error::ServiceError;
use crate::pipeline::FusedTip;

/// Name of the covariance STRING (`TipToReferenceCovariance` would exceed 20 bytes).
pub const COVARIANCE_DEVICE: &str = "TipCovariance";
/// Service-level status STRING.
pub const SERVICE_STATUS_DEVICE: &str = "TipTrackStatus";
/// v2 metadata key: the 9 entries of the 3×3 position covariance, row-major, mm², space-separated.
pub const COVARIANCE_KEY: &str = "PositionCovariance";
/// v2 metadata key, where the method estimates the tip's axis (z of the TRANSFORM's rotation):
/// its 3×3 covariance across the axis, row-major, rad², space-separated.
pub const AXIS_COVARIANCE_KEY: &str = "TipAxisCovariance";
/// The tip's 6×6 pose covariance: [position (mm); rotation vector (rad)], 36 numbers row-major,
/// mm², mm·rad, rad² (the cross blocks 0: not modelled), when the orientation is tracked.
pub const POSE_COVARIANCE_KEY: &str = "TipPoseCovariance";

/// One message in the header versions asked for (`None`: not encoded, no client reads it).
#[derive(Debug, Clone)]
pub struct Outgoing {
    pub v1: Option<Arc<Vec<u8>>>,
    pub v2: Option<Arc<Vec<u8>>>,
}

impl Outgoing {
    /// The same bytes for every client (a forwarded frame).
    pub fn same(bytes: Vec<u8>) -> Self {
        let b = Arc::new(bytes);
        Outgoing { v1: Some(b.clone()), v2: Some(b) }
    }

    /// The bytes for a client of header version 2 (`v2`) or 1; the other version when that one
    /// was not made (a client that changed version since the versions were asked for).
    pub fn for_client(&self, v2: bool) -> Option<&Arc<Vec<u8>>> {
        if v2 {
            self.v2.as_ref().or(self.v1.as_ref())
        } else {
            self.v1.as_ref().or(self.v2.as_ref())
        }
    }
}

/// The header versions the connected clients read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Versions {
    pub v1: bool,
    pub v2: bool,
}

impl Versions {
    pub const BOTH: Versions = Versions { v1: true, v2: true };
}

fn stamp(t_ns: i64) -> Timestamp {
    // Before 1970 cannot be put on the wire; "unset" is the honest fallback.
    Timestamp::from_nanos(t_ns).unwrap_or(Timestamp::UNSET)
}

fn encode(m: &Message, what: &str) -> Result<Vec<u8>, ServiceError> {
    m.encode().map_err(|source| ServiceError::Encode { what: what.into(), source })
}

/// `content` in the versions of `want`; the v2 metadata `meta` is made only if v2 is.
fn both(device: &str, t_ns: i64, content: Content, meta: impl FnOnce() -> Vec<(&'static str, String)>, want: Versions) -> Result<Outgoing, ServiceError> {
    let mut m = Message::new(device, content).map_err(|source| ServiceError::Encode { what: device.into(), source })?;
    m.timestamp = stamp(t_ns);
    let v1 = if want.v1 { Some(Arc::new(encode(&m, device)?)) } else { None };
    let v2 = if want.v2 {
        m.version = 2;
        for (k, v) in meta() {
            m.metadata.push_str(k, &v);
        }
        Some(Arc::new(encode(&m, device)?))
    } else {
        None
    };
    Ok(Outgoing { v1, v2 })
}

fn string(device: &str, t_ns: i64, json: &str, want: Versions) -> Result<Outgoing, ServiceError> {
    both(device, t_ns, Content::String(StringMessage::text(json)), Vec::new, want)
}

#[derive(Serialize)]
struct CovarianceJson<'a> {
    t_ns: i64,
    position_covariance_mm2: &'a [[f64; 3]; 3],
    #[serde(skip_serializing_if = "Option::is_none")]
    axis_covariance_rad2: Option<&'a [[f64; 3]; 3]>,
    #[serde(skip_serializing_if = "Option::is_none")]
    rotation_covariance_rad2: Option<&'a [[f64; 3]; 3]>,
    sources: Vec<&'a str>,
}

fn flat(m: &[[f64; 3]; 3]) -> String {
    m.iter().flatten().map(|v| v.to_string()).collect::<Vec<_>>().join(" ")
}

/// The 6×6 block-diagonal pose covariance of `position` and `rotation`, row-major.
fn pose_flat(position: &[[f64; 3]; 3], rotation: &[[f64; 3]; 3]) -> String {
    (0..6)
        .flat_map(|i| (0..6).map(move |j| if i < 3 && j < 3 { position[i][j] } else if i >= 3 && j >= 3 { rotation[i - 3][j - 3] } else { 0.0 }))
        .map(|v| v.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

/// TRANSFORM `device` + STRING `TipCovariance` for one fused tip, in the versions of `want`
/// (none: nothing is encoded).
pub fn fused_messages(device: &str, tip: &FusedTip, sensor_names: &[String], want: Versions) -> Result<Vec<Outgoing>, ServiceError> {
    if !(want.v1 || want.v2) {
        return Ok(Vec::new());
    }
    let sources: Vec<&str> = tip.sources.iter().filter_map(|&i| sensor_names.get(i).map(String::as_str)).collect();
    let meta = || {
        let mut meta = vec![
            ("TransformStatus", "OK".to_string()),
            (COVARIANCE_KEY, flat(&tip.position_cov)),
            ("TipTrackSources", sources.join(",")),
        ];
        if let Some(c) = &tip.heading_cov {
            meta.push((AXIS_COVARIANCE_KEY, flat(c)));
        }
        if let Some(r) = &tip.rotation_cov {
            meta.push((POSE_COVARIANCE_KEY, pose_flat(&tip.position_cov, r)));
        }
        meta
    };
    let transform = both(device, tip.t_ns, Content::Transform(Transform::new(tip.tip_to_reference)), meta, want)?;
    let json = serde_json::to_string(&CovarianceJson {
        t_ns: tip.t_ns,
        position_covariance_mm2: &tip.position_cov,
        axis_covariance_rad2: tip.heading_cov.as_ref(),
        rotation_covariance_rad2: tip.rotation_cov.as_ref(),
        sources,
    })
    .expect("covariance serialises");
    Ok(vec![transform, string(COVARIANCE_DEVICE, tip.t_ns, &json, want)?])
}

/// One `<sensor>Status` STRING per sensor.
pub fn status_messages(reports: &[SensorReport], want: Versions) -> Result<Vec<Outgoing>, ServiceError> {
    reports
        .iter()
        .map(|r| {
            let json = serde_json::to_string(r).expect("status serialises");
            string(&format!("{}Status", r.sensor), r.t_ns, &json, want)
        })
        .collect()
}

pub fn service_status(t_ns: i64, json: &str, want: Versions) -> Result<Outgoing, ServiceError> {
    string(SERVICE_STATUS_DEVICE, t_ns, json, want)
}

/// A running digest of fused outputs (time, pose and covariance, bit for bit), kept by the live
/// service and by replay: equal digests over equal counts is the bit-exact replay check, without
/// keeping hours of outputs in memory. (std's SipHash with fixed keys: the same in both, which
/// run in the same build.)
#[derive(Debug, Clone, Default)]
pub struct OutputDigest {
    h: std::hash::DefaultHasher,
}

impl OutputDigest {
    pub fn add(&mut self, tip: &FusedTip) {
        use std::hash::Hasher;
        self.h.write_i64(tip.t_ns);
        for v in tip.tip_to_reference.iter().flatten().chain(tip.position_cov.iter().flatten()).chain(tip.heading_cov.iter().flatten().flatten()).chain(tip.rotation_cov.iter().flatten().flatten()) {
            self.h.write_u64(v.to_bits());
        }
        for &s in &tip.sources {
            self.h.write_usize(s);
        }
    }

    pub fn hex(&self) -> String {
        use std::hash::Hasher;
        format!("{:016x}", self.h.finish())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tip() -> FusedTip {
        let mut m = [[0.0; 4]; 4];
        (0..4).for_each(|i| m[i][i] = 1.0);
        FusedTip { t_ns: 1_700_000_000_000_000_000, tip_to_reference: m, position_cov: [[0.25, 0.0, 0.0], [0.0, 0.25, 0.0], [0.0, 0.0, 0.5]], heading_cov: None, rotation_cov: None, sources: vec![0] }
    }

    #[test]
    fn only_the_versions_asked_for_are_encoded_and_a_client_of_the_other_still_gets_one() {
        let names = ["optical".to_string()];
        let v1_only = fused_messages("TipToReference", &tip(), &names, Versions { v1: true, v2: false }).unwrap();
        assert!(v1_only.iter().all(|m| m.v1.is_some() && m.v2.is_none()));
        // A client that upgraded after the versions were asked for gets the v1 bytes, not nothing.
        assert_eq!(v1_only[0].for_client(true), v1_only[0].v1.as_ref());
        let both = fused_messages("TipToReference", &tip(), &names, Versions::BOTH).unwrap();
        assert_eq!(both[0].v1, v1_only[0].v1, "the v1 encoding does not depend on what else is made");
        let v2 = both[0].v2.as_ref().unwrap();
        assert_eq!(&v2[..2], &[0, 2], "header version 2");
        assert!(v2.windows(COVARIANCE_KEY.len()).any(|w| w == COVARIANCE_KEY.as_bytes()), "v2 carries the covariance metadata");
        assert!(fused_messages("TipToReference", &tip(), &names, Versions { v1: false, v2: false }).unwrap().is_empty(), "no client, nothing encoded");
    }
}
