//! STRING: ENCODING u16 (IANA MIBenum, 3 = US-ASCII), LENGTH u16, then LENGTH bytes.
//! Spec: string.md.

use crate::error::{DecodeError, EncodeError};
use crate::metadata::{ENCODING_US_ASCII, ENCODING_UTF8};
use crate::wire::Reader;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StringMessage {
    pub encoding: u16,
    /// At most 65535 bytes.
    pub bytes: Vec<u8>,
}

impl StringMessage {
    /// Tagged US-ASCII when the text is ASCII, UTF-8 otherwise.
    pub fn text(s: &str) -> Self {
        let encoding = if s.is_ascii() { ENCODING_US_ASCII } else { ENCODING_UTF8 };
        StringMessage { encoding, bytes: s.as_bytes().to_vec() }
    }

    /// The text, if declared US-ASCII or UTF-8 and valid UTF-8.
    pub fn as_str(&self) -> Option<&str> {
        match self.encoding {
            ENCODING_US_ASCII | ENCODING_UTF8 => std::str::from_utf8(&self.bytes).ok(),
            _ => None,
        }
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        let len = self.bytes.len();
        if len > u16::MAX as usize {
            return Err(EncodeError::TooLarge { field: "STRING LENGTH", len: len as u64, max: u16::MAX as u64 });
        }
        out.extend_from_slice(&self.encoding.to_be_bytes());
        out.extend_from_slice(&(len as u16).to_be_bytes());
        out.extend_from_slice(&self.bytes);
        Ok(())
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(content);
        let encoding = r.u16("ENCODING")?;
        let declared = r.u16("LENGTH")?;
        if r.remaining() != declared as usize {
            return Err(DecodeError::StringLength { declared, actual: r.remaining() });
        }
        Ok(StringMessage { encoding, bytes: r.take(declared as usize, "STRING")?.to_vec() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_and_checks() {
        let s = StringMessage::text("hello");
        let mut out = Vec::new();
        s.encode(&mut out).unwrap();
        assert_eq!(out, b"\x00\x03\x00\x05hello");
        assert_eq!(StringMessage::decode(&out).unwrap().as_str(), Some("hello"));
        assert_eq!(StringMessage::decode(&out[..8]), Err(DecodeError::StringLength { declared: 5, actual: 4 }));
        let big = StringMessage { encoding: 3, bytes: vec![b'a'; 65536] };
        assert!(matches!(big.encode(&mut Vec::new()), Err(EncodeError::TooLarge { len: 65536, .. })));
    }
}
