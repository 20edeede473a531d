//! STATUS: C u16, SUB_CODE i64, ERROR_NAME `char[20]`, MESSAGE (NUL-terminated, rest of content).
//! Spec: status.md. Content = 30 + message length + 1.

use crate::error::{DecodeError, EncodeError};
use crate::fixed_str::ErrorName;
use crate::wire::Reader;

const FIXED_SIZE: usize = 30;

/// Values of the C field (status.md).
pub mod status_code {
    pub const INVALID: u16 = 0;
    pub const OK: u16 = 1;
    pub const UNKNOWN_ERROR: u16 = 2;
    pub const PANIC: u16 = 3;
    pub const NOT_FOUND: u16 = 4;
    pub const ACCESS_DENIED: u16 = 5;
    pub const BUSY: u16 = 6;
    /// Time out / connection lost.
    pub const TIME_OUT: u16 = 7;
    pub const OVERFLOW: u16 = 8;
    pub const CHECKSUM_ERROR: u16 = 9;
    pub const CONFIGURATION_ERROR: u16 = 10;
    pub const RESOURCE_ERROR: u16 = 11;
    pub const ILLEGAL_INSTRUCTION: u16 = 12;
    pub const NOT_READY: u16 = 13;
    pub const MANUAL_MODE: u16 = 14;
    pub const DISABLED: u16 = 15;
    pub const NOT_PRESENT: u16 = 16;
    pub const UNKNOWN_VERSION: u16 = 17;
    pub const HARDWARE_FAILURE: u16 = 18;
    pub const SHUTTING_DOWN: u16 = 19;
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    /// See [`status_code`]; unknown codes are kept, not rejected.
    pub code: u16,
    pub subcode: i64,
    pub error_name: ErrorName,
    /// Decoded as UTF-8, invalid sequences replaced (the spec says ASCII; this is informational
    /// text, so a bad byte should not cost the whole status).
    pub message: String,
}

impl Status {
    pub fn ok() -> Self {
        Status { code: status_code::OK, subcode: 0, error_name: ErrorName::empty(), message: String::new() }
    }

    pub(crate) fn encode(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        if let Some(at) = self.message.bytes().position(|b| b == 0) {
            return Err(EncodeError::StatusMessageHasNul { at });
        }
        out.extend_from_slice(&self.code.to_be_bytes());
        out.extend_from_slice(&self.subcode.to_be_bytes());
        out.extend_from_slice(&self.error_name.to_wire());
        out.extend_from_slice(self.message.as_bytes());
        out.push(0);
        Ok(())
    }

    pub(crate) fn decode(content: &[u8]) -> Result<Self, DecodeError> {
        if content.len() <= FIXED_SIZE {
            return Err(DecodeError::StatusTooShort { actual: content.len() });
        }
        let last = content[content.len() - 1];
        if last != 0 {
            return Err(DecodeError::StatusNotTerminated { last });
        }
        let mut r = Reader::new(content);
        let code = r.u16("C")?;
        let subcode = r.i64("SUB_CODE")?;
        let error_name = ErrorName::from_wire(&r.array("ERROR_NAME")?);
        let rest = r.take(r.remaining(), "MESSAGE")?;
        // C semantics: the text ends at the first NUL.
        let text = &rest[..rest.iter().position(|&b| b == 0).unwrap_or(rest.len())];
        Ok(Status { code, subcode, error_name, message: String::from_utf8_lossy(text).into_owned() })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_and_checks() {
        let s = Status { code: 7, subcode: -3, error_name: ErrorName::new("Timeout").unwrap(), message: "lost".into() };
        let mut out = Vec::new();
        s.encode(&mut out).unwrap();
        assert_eq!(out.len(), 30 + 4 + 1);
        assert_eq!(Status::decode(&out).unwrap(), s);
        assert_eq!(Status::decode(&out[..30]), Err(DecodeError::StatusTooShort { actual: 30 }));
        assert_eq!(Status::decode(&out[..34]), Err(DecodeError::StatusNotTerminated { last: b't' }));
        let bad = Status { message: "a\0b".into(), ..s };
        assert_eq!(bad.encode(&mut Vec::new()), Err(EncodeError::StatusMessageHasNul { at: 1 }));
    }
}
