//! The 58-byte message header and the 12-byte extended header of header version 2.
//! Spec: header.md (V u16, TYPE `char[12]`, DEVICE_NAME `char[20]`, TIME_STAMP u64, BODY_SIZE u64,
//! CRC u64, all big-endian) and v3_proposal.md (EXT_HEADER_SIZE u16, META_HEADER_SIZE u16,
//! META_SIZE u32, MSG_ID u32).

use crate::fixed_str::{DeviceName, TypeName};
use crate::timestamp::Timestamp;
use crate::wire::Reader;
use crate::DecodeError;

/// Size of the fixed header in bytes.
pub const HEADER_SIZE: usize = 58;
/// Size of the extended header this codec writes (header version 2).
pub const EXT_HEADER_SIZE: usize = 12;

/// The fixed header, field for field. Any 58 bytes decode to a `Header`; whether the values make
/// sense is judged later (body size by the frame decoder, the rest by `Message::decode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// 1 = protocol v1/v2 body; 2 = protocol v3 body with extended header and metadata.
    pub version: u16,
    pub type_name: TypeName,
    pub device_name: DeviceName,
    pub timestamp: Timestamp,
    /// Bytes after the header; for version 2 this includes extended header and metadata.
    pub body_size: u64,
    /// CRC-64 of the whole body.
    pub crc: u64,
}

impl Header {
    pub fn encode(&self) -> [u8; HEADER_SIZE] {
        let mut out = [0u8; HEADER_SIZE];
        out[0..2].copy_from_slice(&self.version.to_be_bytes());
        out[2..14].copy_from_slice(&self.type_name.to_wire());
        out[14..34].copy_from_slice(&self.device_name.to_wire());
        out[34..42].copy_from_slice(&self.timestamp.0.to_be_bytes());
        out[42..50].copy_from_slice(&self.body_size.to_be_bytes());
        out[50..58].copy_from_slice(&self.crc.to_be_bytes());
        out
    }

    pub fn decode(bytes: &[u8; HEADER_SIZE]) -> Header {
        let be64 = |at: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[at..at + 8]);
            u64::from_be_bytes(b)
        };
        let mut type_field = [0u8; 12];
        type_field.copy_from_slice(&bytes[2..14]);
        let mut name_field = [0u8; 20];
        name_field.copy_from_slice(&bytes[14..34]);
        Header {
            version: u16::from_be_bytes([bytes[0], bytes[1]]),
            type_name: TypeName::from_wire(&type_field),
            device_name: DeviceName::from_wire(&name_field),
            timestamp: Timestamp(be64(34)),
            body_size: be64(42),
            crc: be64(50),
        }
    }
}

/// The extended header at the start of a version-2 body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ExtHeader {
    /// 12 today; a larger value means extension fields this codec skips.
    pub ext_header_size: u16,
    /// INDEX_COUNT (2 bytes) + 8 bytes per metadata entry; 0 is accepted as "no metadata".
    pub meta_header_size: u16,
    /// Bytes of keys and values.
    pub meta_size: u32,
    pub message_id: u32,
}

impl ExtHeader {
    pub fn encode(&self) -> [u8; EXT_HEADER_SIZE] {
        let mut out = [0u8; EXT_HEADER_SIZE];
        out[0..2].copy_from_slice(&self.ext_header_size.to_be_bytes());
        out[2..4].copy_from_slice(&self.meta_header_size.to_be_bytes());
        out[4..8].copy_from_slice(&self.meta_size.to_be_bytes());
        out[8..12].copy_from_slice(&self.message_id.to_be_bytes());
        out
    }

    /// Reads the 12 base bytes; the caller skips up to `ext_header_size`.
    pub fn decode(body: &[u8]) -> Result<ExtHeader, DecodeError> {
        let mut r = Reader::new(body);
        let ext = ExtHeader {
            ext_header_size: r.u16("EXT_HEADER_SIZE")?,
            meta_header_size: r.u16("META_HEADER_SIZE")?,
            meta_size: r.u32("META_SIZE")?,
            message_id: r.u32("MSG_ID")?,
        };
        if (ext.ext_header_size as usize) < EXT_HEADER_SIZE {
            return Err(DecodeError::ExtHeaderTooSmall(ext.ext_header_size));
        }
        Ok(ext)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_round_trip_and_layout() {
        let h = Header {
            version: 2,
            type_name: TypeName::new("TRANSFORM").unwrap(),
            device_name: DeviceName::new("StylusToTracker").unwrap(),
            timestamp: Timestamp::from_parts(0x0102_0304, 0x8000_0000),
            body_size: 48,
            crc: 0xDEAD_BEEF_0000_0001,
        };
        let b = h.encode();
        assert_eq!(&b[0..2], &[0, 2]);
        assert_eq!(&b[2..14], b"TRANSFORM\0\0\0");
        assert_eq!(&b[34..42], &[1, 2, 3, 4, 0x80, 0, 0, 0]);
        assert_eq!(&b[42..50], &[0, 0, 0, 0, 0, 0, 0, 48]);
        assert_eq!(Header::decode(&b), h);
    }

    #[test]
    fn ext_header_checks_minimum() {
        let e = ExtHeader { ext_header_size: 12, meta_header_size: 18, meta_size: 32, message_id: 7 };
        assert_eq!(ExtHeader::decode(&e.encode()).unwrap(), e);
        let small = ExtHeader { ext_header_size: 11, ..e };
        assert_eq!(ExtHeader::decode(&small.encode()), Err(DecodeError::ExtHeaderTooSmall(11)));
        assert!(matches!(ExtHeader::decode(&[0, 12, 0]), Err(DecodeError::Truncated { .. })));
    }
}
