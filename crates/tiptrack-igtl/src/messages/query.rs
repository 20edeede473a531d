//! Query and control messages: GET_ (request one), STT_ (start streaming), STP_ (stop), RTS_
//! (reply to a query). Spec: transform.md (GET_TRANS, STT_TRANS, STP_TRANS, RTS_TRANS: TYPE is
//! `char[12]`, so not "GET_TRANSFORM"), trackingdata.md / qtrackingdata.md (STT_TDATA: RESOL u32 ms,
//! COORD_NAME `char[32]`; RTS_: status u8), status.md (GET_STATUS).

use crate::error::DecodeError;
use crate::fixed_str::CoordName;
use crate::wire::Reader;

/// Body of STT_TDATA / STT_QTDATA.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StartTracking {
    /// Minimum interval between frames in ms; 0 = as fast as possible.
    pub resolution_ms: u32,
    /// Empty = the server's default coordinate system.
    pub coord_name: CoordName,
}

/// RTS_ status byte values.
pub const RTS_SUCCESS: u8 = 0;
pub const RTS_ERROR: u8 = 1;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Query {
    GetTransform,
    StartTransform,
    StopTransform,
    RtsTransform(u8),
    GetStatus,
    /// STT_STATUS / STP_STATUS are not in the v3 type table; kept for peers that use them.
    StartStatus,
    StopStatus,
    GetTData,
    StartTData(StartTracking),
    StopTData,
    RtsTData(u8),
    GetQtData,
    StartQtData(StartTracking),
    StopQtData,
    RtsQtData(u8),
}

impl Query {
    pub fn type_name(&self) -> &'static str {
        match self {
            Query::GetTransform => "GET_TRANS",
            Query::StartTransform => "STT_TRANS",
            Query::StopTransform => "STP_TRANS",
            Query::RtsTransform(_) => "RTS_TRANS",
            Query::GetStatus => "GET_STATUS",
            Query::StartStatus => "STT_STATUS",
            Query::StopStatus => "STP_STATUS",
            Query::GetTData => "GET_TDATA",
            Query::StartTData(_) => "STT_TDATA",
            Query::StopTData => "STP_TDATA",
            Query::RtsTData(_) => "RTS_TDATA",
            Query::GetQtData => "GET_QTDATA",
            Query::StartQtData(_) => "STT_QTDATA",
            Query::StopQtData => "STP_QTDATA",
            Query::RtsQtData(_) => "RTS_QTDATA",
        }
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) {
        match self {
            Query::RtsTransform(s) | Query::RtsTData(s) | Query::RtsQtData(s) => out.push(*s),
            Query::StartTData(st) | Query::StartQtData(st) => {
                out.extend_from_slice(&st.resolution_ms.to_be_bytes());
                out.extend_from_slice(&st.coord_name.to_wire());
            }
            _ => {}
        }
    }

    /// `None` when `type_name` is not a query this codec knows.
    pub(crate) fn decode(type_name: &[u8], content: &[u8]) -> Option<Result<Query, DecodeError>> {
        let q: fn(&[u8]) -> Result<Query, DecodeError> = match type_name {
            b"GET_TRANS" => |c| empty(c, Query::GetTransform),
            b"STT_TRANS" => |c| empty(c, Query::StartTransform),
            b"STP_TRANS" => |c| empty(c, Query::StopTransform),
            b"RTS_TRANS" => |c| rts(c, "RTS_TRANS").map(Query::RtsTransform),
            b"GET_STATUS" => |c| empty(c, Query::GetStatus),
            b"STT_STATUS" => |c| empty(c, Query::StartStatus),
            b"STP_STATUS" => |c| empty(c, Query::StopStatus),
            b"GET_TDATA" => |c| empty(c, Query::GetTData),
            b"STT_TDATA" => |c| start(c, "TDATA").map(Query::StartTData),
            b"STP_TDATA" => |c| empty(c, Query::StopTData),
            b"RTS_TDATA" => |c| rts(c, "RTS_TDATA").map(Query::RtsTData),
            b"GET_QTDATA" => |c| empty(c, Query::GetQtData),
            b"STT_QTDATA" => |c| start(c, "QTDATA").map(Query::StartQtData),
            b"STP_QTDATA" => |c| empty(c, Query::StopQtData),
            b"RTS_QTDATA" => |c| rts(c, "RTS_QTDATA").map(Query::RtsQtData),
            _ => return None,
        };
        Some(q(content))
    }
}

fn empty(content: &[u8], q: Query) -> Result<Query, DecodeError> {
    if !content.is_empty() {
        return Err(DecodeError::ContentSize { type_name: q.type_name(), expected: 0, actual: content.len() });
    }
    Ok(q)
}

fn rts(content: &[u8], type_name: &'static str) -> Result<u8, DecodeError> {
    if content.len() != 1 {
        return Err(DecodeError::ContentSize { type_name, expected: 1, actual: content.len() });
    }
    Ok(content[0])
}

/// 36 bytes per spec; 4 bytes (RESOL only) is accepted because the spec marks the coordinate
/// name optional ("not included if action = 2").
fn start(content: &[u8], type_name: &'static str) -> Result<StartTracking, DecodeError> {
    if content.len() != 4 && content.len() != 36 {
        return Err(DecodeError::StartTrackingSize { type_name, actual: content.len() });
    }
    let mut r = Reader::new(content);
    let resolution_ms = r.u32("RESOL")?;
    let coord_name =
        if r.remaining() == 32 { CoordName::from_wire(&r.array("COORD_NAME")?) } else { CoordName::empty() };
    Ok(StartTracking { resolution_ms, coord_name })
}
