//! A whole message: header fields, optional version-2 extended header and metadata, content.
//! Spec: header.md and v3_proposal.md. Version-2 body = extended header (12 B) + content +
//! metadata header + metadata; BODY_SIZE and the CRC cover all of it.

use crate::crc::crc64;
use crate::error::{DecodeError, EncodeError};
use crate::fixed_str::{DeviceName, TypeName};
use crate::frame::{Frame, Limits};
use crate::header::{ExtHeader, Header, EXT_HEADER_SIZE, HEADER_SIZE};
use crate::messages::Content;
use crate::metadata::Metadata;
use crate::timestamp::Timestamp;

/// Whether `decode_with` verifies the header CRC. PLUS ships with its own check disabled, but we
/// verify by default so that a corrupting peer shows up in the error counts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CrcCheck {
    #[default]
    Verify,
    Skip,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// Header version: 1 (plain body) or 2 (extended header + metadata). PLUS only sends its
    /// tool-status metadata to clients that have sent it a version-2 message.
    pub version: u16,
    pub device_name: DeviceName,
    pub timestamp: Timestamp,
    /// MSG_ID of the extended header; must be 0 for version 1.
    pub message_id: u32,
    /// Must be empty for version 1 (encoding refuses rather than dropping it, unlike pyigtl).
    pub metadata: Metadata,
    pub content: Content,
}

impl Message {
    /// Version 1, timestamp unset, no metadata. Fails if the name exceeds 20 bytes.
    pub fn new(device_name: &str, content: Content) -> Result<Self, EncodeError> {
        Ok(Message {
            version: 1,
            device_name: DeviceName::new(device_name)?,
            timestamp: Timestamp::UNSET,
            message_id: 0,
            metadata: Metadata::new(),
            content,
        })
    }

    pub fn type_name(&self) -> TypeName {
        self.content.type_name()
    }

    /// Header and body as they go on the wire.
    pub fn encode_frame(&self) -> Result<Frame, EncodeError> {
        let mut body = Vec::new();
        match self.version {
            1 => {
                if !self.metadata.is_empty() {
                    return Err(EncodeError::NeedsVersion2 { what: "metadata" });
                }
                if self.message_id != 0 {
                    return Err(EncodeError::NeedsVersion2 { what: "a message id" });
                }
                self.content.encode(&mut body)?;
            }
            2 => {
                let (meta_head, meta_body) = self.metadata.encode()?;
                let ext = ExtHeader {
                    ext_header_size: EXT_HEADER_SIZE as u16,
                    // metadata.encode() bounds the entry count so this fits in u16.
                    meta_header_size: meta_head.len() as u16,
                    meta_size: meta_body.len() as u32,
                    message_id: self.message_id,
                };
                body.extend_from_slice(&ext.encode());
                self.content.encode(&mut body)?;
                body.extend_from_slice(&meta_head);
                body.extend_from_slice(&meta_body);
            }
            v => return Err(EncodeError::UnsupportedVersion(v)),
        }
        let header = Header {
            version: self.version,
            type_name: self.type_name(),
            device_name: self.device_name,
            timestamp: self.timestamp,
            body_size: body.len() as u64,
            crc: crc64(&body),
        };
        Ok(Frame { header, body })
    }

    /// The complete wire bytes (header + body).
    pub fn encode(&self) -> Result<Vec<u8>, EncodeError> {
        Ok(self.encode_frame()?.to_bytes())
    }

    /// Decode one frame, verifying its CRC.
    pub fn decode(frame: &Frame) -> Result<Message, DecodeError> {
        Self::decode_with(frame, CrcCheck::Verify)
    }

    pub fn decode_with(frame: &Frame, crc: CrcCheck) -> Result<Message, DecodeError> {
        let h = &frame.header;
        let body = &frame.body[..];
        if body.len() as u64 != h.body_size {
            return Err(DecodeError::BodySizeMismatch { declared: h.body_size, actual: body.len() as u64 });
        }
        if crc == CrcCheck::Verify {
            frame.verify_crc()?;
        }
        let (content, metadata, message_id) = match h.version {
            1 => (body, Metadata::new(), 0),
            2 => {
                let ext = ExtHeader::decode(body)?;
                let (e, mh, ms) = (ext.ext_header_size as u64, ext.meta_header_size as u64, ext.meta_size as u64);
                if e + mh + ms > h.body_size {
                    return Err(DecodeError::SectionsExceedBody {
                        ext_header_size: ext.ext_header_size,
                        meta_header_size: ext.meta_header_size,
                        meta_size: ext.meta_size,
                        body_size: h.body_size,
                    });
                }
                // All three bounds are ≤ body.len() by the check above.
                let meta_body_at = body.len() - ms as usize;
                let meta_head_at = meta_body_at - mh as usize;
                let metadata = Metadata::decode(&body[meta_head_at..meta_body_at], &body[meta_body_at..])?;
                (&body[e as usize..meta_head_at], metadata, ext.message_id)
            }
            v => return Err(DecodeError::UnsupportedVersion(v)),
        };
        Ok(Message {
            version: h.version,
            device_name: h.device_name,
            timestamp: h.timestamp,
            message_id,
            metadata,
            content: Content::decode(&h.type_name, content)?,
        })
    }

    /// Decode exactly one complete message from `bytes` (header + body, nothing after), with the
    /// default limits. For streams use `FrameDecoder`.
    pub fn from_bytes(bytes: &[u8]) -> Result<Message, DecodeError> {
        Self::from_bytes_with(bytes, &Limits::default())
    }

    pub fn from_bytes_with(bytes: &[u8], limits: &Limits) -> Result<Message, DecodeError> {
        let Some(head) = bytes.first_chunk::<HEADER_SIZE>() else {
            return Err(DecodeError::ShortHeader { needed: HEADER_SIZE, actual: bytes.len() });
        };
        let header = Header::decode(head);
        if header.body_size > limits.max_body_size {
            return Err(DecodeError::BodyTooLarge { body_size: header.body_size, max: limits.max_body_size });
        }
        let rest = &bytes[HEADER_SIZE..];
        if (rest.len() as u64) < header.body_size {
            return Err(DecodeError::BodySizeMismatch { declared: header.body_size, actual: rest.len() as u64 });
        }
        let n = header.body_size as usize;
        if rest.len() > n {
            return Err(DecodeError::TrailingBytes { trailing: rest.len() - n });
        }
        Message::decode(&Frame { header, body: rest.to_vec() })
    }
}
