//! Errors of the codec. Every variant names the field and carries the offending values, so a
//! log line is enough to tell a sender bug from a hostile or corrupted stream.

use thiserror::Error;

/// The byte stream can no longer be split into messages. Fatal: after this the caller must close
/// the connection, because the next header position is unknown.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum FrameError {
    /// Checked on the 58-byte header, before a single body byte is buffered.
    #[error("BODY_SIZE {body_size} exceeds the limit of {max} bytes (device {device:?}, type {type_name:?})")]
    BodyTooLarge { body_size: u64, max: u64, type_name: String, device: String },
}

/// One frame could not be decoded. Not fatal: the frame boundaries are intact, so the caller
/// counts the error and continues with the next frame.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum DecodeError {
    #[error("CRC mismatch: header says {in_header:#018x}, body computes to {computed:#018x}")]
    CrcMismatch { in_header: u64, computed: u64 },
    #[error("header version {0} is not supported (1 and 2 are)")]
    UnsupportedVersion(u16),
    #[error("body is {actual} bytes but BODY_SIZE says {declared}")]
    BodySizeMismatch { declared: u64, actual: u64 },
    #[error("BODY_SIZE {body_size} exceeds the limit of {max} bytes")]
    BodyTooLarge { body_size: u64, max: u64 },
    #[error("input is {actual} bytes, a header needs {needed}")]
    ShortHeader { needed: usize, actual: usize },
    #[error("{trailing} bytes follow the message")]
    TrailingBytes { trailing: usize },
    #[error("{field}: need {needed} bytes, only {available} left")]
    Truncated { field: &'static str, needed: usize, available: usize },
    #[error("EXT_HEADER_SIZE {0} is below the 12-byte minimum")]
    ExtHeaderTooSmall(u16),
    #[error("EXT_HEADER_SIZE {ext_header_size} + META_HEADER_SIZE {meta_header_size} + META_SIZE {meta_size} exceed BODY_SIZE {body_size}")]
    SectionsExceedBody { ext_header_size: u16, meta_header_size: u16, meta_size: u32, body_size: u64 },
    #[error("META_HEADER_SIZE {meta_header_size} does not match INDEX_COUNT {index_count} (expected {expected})")]
    MetaHeaderSize { meta_header_size: u16, index_count: u16, expected: u32 },
    #[error("metadata keys and values sum to {sum} bytes but META_SIZE is {meta_size}")]
    MetaSizeMismatch { meta_size: u32, sum: u64 },
    #[error("metadata key {index} is empty (KEY_SIZE must be > 0)")]
    EmptyMetaKey { index: usize },
    #[error("metadata key {index} is not UTF-8")]
    MetaKeyNotUtf8 { index: usize },
    #[error("{type_name} content must be {expected} bytes, got {actual}")]
    ContentSize { type_name: &'static str, expected: usize, actual: usize },
    #[error("{type_name} content must be a multiple of {element} bytes, got {actual}")]
    ContentNotMultiple { type_name: &'static str, element: usize, actual: usize },
    #[error("POSITION content must be 12, 24 or 28 bytes, got {actual}")]
    PositionSize { actual: usize },
    #[error("STT_{type_name} content must be 4 or 36 bytes, got {actual}")]
    StartTrackingSize { type_name: &'static str, actual: usize },
    #[error("STATUS content must be at least 31 bytes (30 fixed + NUL), got {actual}")]
    StatusTooShort { actual: usize },
    #[error("STATUS message is not NUL-terminated (last byte {last:#04x})")]
    StatusNotTerminated { last: u8 },
    #[error("STRING declares LENGTH {declared} but {actual} bytes follow the 4-byte prefix")]
    StringLength { declared: u16, actual: usize },
    #[error("SENSOR declares LARRAY {larray} ({expected} bytes) but content is {actual} bytes")]
    SensorLength { larray: u8, expected: usize, actual: usize },
    #[error("NDARRAY scalar type {code} is none of OpenIGTLink's (2-7 integers, 10 float32, 11 float64, 13 complex)")]
    NdArrayType { code: u8 },
    #[error("NDARRAY of {dim} dimensions, {elements} elements, needs {expected} bytes of content but has {actual}")]
    NdArrayLength { dim: u8, elements: usize, expected: usize, actual: usize },
}

/// A value cannot be represented on the wire. Nothing is ever truncated silently.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum EncodeError {
    #[error("name {name:?} is {len} bytes, the field holds at most {max}")]
    NameTooLong { name: String, len: usize, max: usize },
    #[error("name {name:?} contains a NUL byte, which would end it early on the wire")]
    NameHasNul { name: String },
    #[error("{field} is {len}, the wire format allows at most {max}")]
    TooLarge { field: &'static str, len: u64, max: u64 },
    #[error("metadata key {index} is empty")]
    EmptyMetaKey { index: usize },
    #[error("STATUS message contains a NUL byte at {at}; it is NUL-terminated on the wire")]
    StatusMessageHasNul { at: usize },
    #[error("header version {0} cannot be encoded (1 and 2 can)")]
    UnsupportedVersion(u16),
    #[error("header version 1 cannot carry {what}; use version 2")]
    NeedsVersion2 { what: &'static str },
    #[error("timestamp {nanos} ns is outside 0 ..= 2^32 s - 1 ns, the OpenIGTLink range")]
    TimestampOutOfRange { nanos: i64 },
    #[error("{field}: {value} is not a value of {as_type}")]
    NotRepresentable { field: &'static str, value: String, as_type: &'static str },
    #[error("NDARRAY of SIZE {size:?} needs {expected} values, got {got}")]
    NdArrayShape { size: Vec<u16>, expected: usize, got: usize },
}
