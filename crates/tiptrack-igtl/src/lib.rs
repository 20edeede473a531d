//! Sans-IO OpenIGTLink codec.
//!
//! Pure encode/decode plus an incremental [`FrameDecoder`]: push bytes as they arrive from any
//! transport, pop complete frames, decode each into a [`Message`]. Nothing here opens a socket,
//! reads a clock or allocates more than the configured body limit, so a tokio (or blocking) service
//! can wrap it without the codec knowing.
//!
//! Two error layers, on purpose:
//! - [`FrameError`] (from [`FrameDecoder`]) means the byte stream can no longer be split into
//!   messages; the caller must close the connection.
//! - [`DecodeError`] (from [`Message::decode`]) concerns one frame only, e.g. a bad CRC or a
//!   TRANSFORM with the wrong content size. The stream stays in sync; count it and carry on.
//!
//! Spec: openigtlink/OpenIGTLink `Documents/Protocol/*.md` (protocol v3, header versions 1 and 2).

pub mod crc;
pub mod error;
pub mod fixed_str;
pub mod frame;
pub mod header;
pub mod message;
pub mod messages;
pub mod metadata;
pub mod timestamp;
mod wire;

pub use crc::crc64;
pub use error::{DecodeError, EncodeError, FrameError};
pub use fixed_str::{CoordName, DeviceName, ErrorName, FixedStr, ToolName, TypeName};
pub use frame::{Frame, FrameDecoder, Limits, DEFAULT_MAX_BODY_SIZE};
pub use header::{ExtHeader, Header, EXT_HEADER_SIZE, HEADER_SIZE};
pub use message::{CrcCheck, Message};
pub use messages::{
    Content, NdArray, Position, PositionForm, QtData, QtDataElement, Query, ScalarType, Sensor, StartTracking, Status,
    StringMessage, TData, TDataElement, Transform,
};
pub use metadata::{MetaEntry, Metadata};
pub use timestamp::Timestamp;
