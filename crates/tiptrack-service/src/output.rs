//! What Slicer receives: the fused TRANSFORM, its covariance, and status STRINGs, each encoded
//! once per tick in both header versions (clients get version 2 after they have sent one, as
//! PlusServer does).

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

/// One message in both header versions.
#[derive(Debug, Clone)]
pub struct Outgoing {
    pub v1: Arc<Vec<u8>>,
    pub v2: Arc<Vec<u8>>,
}

fn stamp(t_ns: i64) -> Timestamp {
    // Before 1970 cannot be put on the wire; "unset" is the honest fallback.
    Timestamp::from_nanos(t_ns).unwrap_or(Timestamp::UNSET)
}

fn encode(m: &Message, what: &str) -> Result<Vec<u8>, ServiceError> {
    m.encode().map_err(|source| ServiceError::Encode { what: what.into(), source })
}

fn both(device: &str, t_ns: i64, content: Content, meta: &[(&str, String)]) -> Result<Outgoing, ServiceError> {
    let mut m = Message::new(device, content).map_err(|source| ServiceError::Encode { what: device.into(), source })?;
    m.timestamp = stamp(t_ns);
    let v1 = encode(&m, device)?;
    m.version = 2;
    for (k, v) in meta {
        m.metadata.push_str(k, v);
    }
    let v2 = encode(&m, device)?;
    Ok(Outgoing { v1: Arc::new(v1), v2: Arc::new(v2) })
}

fn string(device: &str, t_ns: i64, json: &str) -> Result<Outgoing, ServiceError> {
    both(device, t_ns, Content::String(StringMessage::text(json)), &[])
}

#[derive(Serialize)]
struct CovarianceJson<'a> {
    t_ns: i64,
    position_covariance_mm2: &'a [[f64; 3]; 3],
    #[serde(skip_serializing_if = "Option::is_none")]
    axis_covariance_rad2: Option<&'a [[f64; 3]; 3]>,
    sources: Vec<&'a str>,
}

fn flat(m: &[[f64; 3]; 3]) -> String {
    m.iter().flatten().map(|v| v.to_string()).collect::<Vec<_>>().join(" ")
}

/// TRANSFORM `device` + STRING `TipCovariance` for one fused tip.
pub fn fused_messages(device: &str, tip: &FusedTip, sensor_names: &[String]) -> Result<Vec<Outgoing>, ServiceError> {
    let sources: Vec<&str> = tip.sources.iter().filter_map(|&i| sensor_names.get(i).map(String::as_str)).collect();
    let mut meta = vec![
        ("TransformStatus", "OK".to_string()),
        (COVARIANCE_KEY, flat(&tip.position_cov)),
        ("TipTrackSources", sources.join(",")),
    ];
    if let Some(c) = &tip.heading_cov {
        meta.push((AXIS_COVARIANCE_KEY, flat(c)));
    }
    let transform = both(device, tip.t_ns, Content::Transform(Transform::new(tip.tip_to_reference)), &meta)?;
    let json = serde_json::to_string(&CovarianceJson {
        t_ns: tip.t_ns,
        position_covariance_mm2: &tip.position_cov,
        axis_covariance_rad2: tip.heading_cov.as_ref(),
        sources,
    })
    .expect("covariance serialises");
    Ok(vec![transform, string(COVARIANCE_DEVICE, tip.t_ns, &json)?])
}

/// One `<sensor>Status` STRING per sensor.
pub fn status_messages(reports: &[SensorReport]) -> Result<Vec<Outgoing>, ServiceError> {
    reports
        .iter()
        .map(|r| {
            let json = serde_json::to_string(r).expect("status serialises");
            string(&format!("{}Status", r.sensor), r.t_ns, &json)
        })
        .collect()
}

pub fn service_status(t_ns: i64, json: &str) -> Result<Outgoing, ServiceError> {
    string(SERVICE_STATUS_DEVICE, t_ns, json)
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
        for v in tip.tip_to_reference.iter().flatten().chain(tip.position_cov.iter().flatten()).chain(tip.heading_cov.iter().flatten().flatten()) {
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
