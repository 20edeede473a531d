//! Type-specific content, dispatched on the header's TYPE. Unknown types stay raw bytes: a peer
//! sending IMAGE or a vendor type must never break the stream.

pub mod ndarray;
pub mod position;
pub mod query;
pub mod sensor;
pub mod status;
pub mod string;
pub mod tdata;
pub mod transform;

pub use ndarray::{NdArray, ScalarType};
pub use position::{Position, PositionForm};
pub use query::{Query, StartTracking};
pub use sensor::Sensor;
pub use status::Status;
pub use string::StringMessage;
pub use tdata::{QtData, QtDataElement, TData, TDataElement};
pub use transform::Transform;

use crate::error::{DecodeError, EncodeError};
use crate::fixed_str::TypeName;

#[derive(Debug, Clone, PartialEq)]
pub enum Content {
    Transform(Transform),
    Position(Position),
    TData(TData),
    QtData(QtData),
    Status(Status),
    String(StringMessage),
    Sensor(Sensor),
    NdArray(NdArray),
    Query(Query),
    /// Any other TYPE, content bytes untouched (for version 2, without extended header and
    /// metadata, which are decoded as usual).
    Raw {
        type_name: TypeName,
        content: Vec<u8>,
    },
}

impl Content {
    pub fn type_name(&self) -> TypeName {
        let s = match self {
            Content::Transform(_) => "TRANSFORM",
            Content::Position(_) => "POSITION",
            Content::TData(_) => "TDATA",
            Content::QtData(_) => "QTDATA",
            Content::Status(_) => "STATUS",
            Content::String(_) => "STRING",
            Content::Sensor(_) => "SENSOR",
            Content::NdArray(_) => "NDARRAY",
            Content::Query(q) => q.type_name(),
            Content::Raw { type_name, .. } => return *type_name,
        };
        // All literals above are ≤ 12 bytes without NUL.
        TypeName::new(s).unwrap_or_default()
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        match self {
            Content::Transform(t) => t.encode(out),
            Content::Position(p) => p.encode(out),
            Content::TData(t) => t.encode(out),
            Content::QtData(q) => q.encode(out),
            Content::Status(s) => s.encode(out)?,
            Content::String(s) => s.encode(out)?,
            Content::Sensor(s) => s.encode(out)?,
            Content::NdArray(a) => a.encode(out)?,
            Content::Query(q) => q.encode(out),
            Content::Raw { content, .. } => out.extend_from_slice(content),
        }
        Ok(())
    }

    pub(crate) fn decode(type_name: &TypeName, content: &[u8]) -> Result<Content, DecodeError> {
        Ok(match type_name.as_bytes() {
            b"TRANSFORM" => Content::Transform(Transform::decode(content)?),
            b"POSITION" => Content::Position(Position::decode(content)?),
            b"TDATA" => Content::TData(TData::decode(content)?),
            b"QTDATA" => Content::QtData(QtData::decode(content)?),
            b"STATUS" => Content::Status(Status::decode(content)?),
            b"STRING" => Content::String(StringMessage::decode(content)?),
            b"SENSOR" => Content::Sensor(Sensor::decode(content)?),
            b"NDARRAY" => Content::NdArray(NdArray::decode(content)?),
            other => match Query::decode(other, content) {
                Some(q) => Content::Query(q?),
                None => Content::Raw { type_name: *type_name, content: content.to_vec() },
            },
        })
    }
}
