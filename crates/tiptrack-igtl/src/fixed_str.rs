//! Fixed-size, NUL-padded character fields (TYPE `char[12]`, DEVICE_NAME `char[20]`, tool NAME
//! `char[20]`, ERROR_NAME `char[20]`, COORD_NAME `char[32]`). Spec: header.md "Unused spaces are padded
//! with 0".
//!
//! Kept as raw bytes so that a peer's non-UTF-8 name never makes a message undecodable;
//! constructing one from a longer string is an error, never a truncation (pyigtl truncates).

use crate::error::EncodeError;
use std::fmt;

/// At most `N` bytes, no NUL inside.
#[derive(Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct FixedStr<const N: usize> {
    bytes: [u8; N],
    len: usize,
}

/// Header TYPE, `char[12]`.
pub type TypeName = FixedStr<12>;
/// Header DEVICE_NAME, `char[20]`.
pub type DeviceName = FixedStr<20>;
/// TDATA/QTDATA element NAME, `char[20]`.
pub type ToolName = FixedStr<20>;
/// STATUS ERROR_NAME, `char[20]`.
pub type ErrorName = FixedStr<20>;
/// STT_TDATA COORD_NAME, `char[32]`.
pub type CoordName = FixedStr<32>;

impl<const N: usize> FixedStr<N> {
    /// Capacity of the wire field in bytes.
    pub const MAX_LEN: usize = N;

    pub const fn empty() -> Self {
        FixedStr { bytes: [0; N], len: 0 }
    }

    /// From a string of at most `N` UTF-8 bytes without NUL.
    pub fn new(s: &str) -> Result<Self, EncodeError> {
        Self::from_bytes(s.as_bytes())
    }

    /// From at most `N` raw bytes without NUL.
    pub fn from_bytes(b: &[u8]) -> Result<Self, EncodeError> {
        let lossy = || String::from_utf8_lossy(b).into_owned();
        if b.len() > N {
            return Err(EncodeError::NameTooLong { name: lossy(), len: b.len(), max: N });
        }
        if b.contains(&0) {
            return Err(EncodeError::NameHasNul { name: lossy() });
        }
        let mut bytes = [0; N];
        bytes[..b.len()].copy_from_slice(b);
        Ok(FixedStr { bytes, len: b.len() })
    }

    /// From the wire field: the name ends at the first NUL (or fills the field); bytes after a
    /// NUL are padding and are dropped.
    pub fn from_wire(field: &[u8; N]) -> Self {
        let len = field.iter().position(|&b| b == 0).unwrap_or(N);
        let mut bytes = [0; N];
        bytes[..len].copy_from_slice(&field[..len]);
        FixedStr { bytes, len }
    }

    /// The NUL-padded wire field.
    pub fn to_wire(&self) -> [u8; N] {
        self.bytes
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    pub fn as_str(&self) -> Result<&str, std::str::Utf8Error> {
        std::str::from_utf8(self.as_bytes())
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl<const N: usize> Default for FixedStr<N> {
    fn default() -> Self {
        Self::empty()
    }
}

impl<const N: usize> TryFrom<&str> for FixedStr<N> {
    type Error = EncodeError;
    fn try_from(s: &str) -> Result<Self, EncodeError> {
        Self::new(s)
    }
}

impl<const N: usize> PartialEq<&str> for FixedStr<N> {
    fn eq(&self, other: &&str) -> bool {
        self.as_bytes() == other.as_bytes()
    }
}

impl<const N: usize> fmt::Display for FixedStr<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&String::from_utf8_lossy(self.as_bytes()))
    }
}

impl<const N: usize> fmt::Debug for FixedStr<N> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(&String::from_utf8_lossy(self.as_bytes()), f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_are_errors_not_truncation() {
        let long = "VeryLongStylusTipToReferenceName";
        assert_eq!(DeviceName::new(long), Err(EncodeError::NameTooLong { name: long.into(), len: 32, max: 20 }));
        assert!(DeviceName::new("a\0b").is_err());
        let exact = DeviceName::new("StylusTipToReference").unwrap();
        assert_eq!(exact.len(), 20);
        assert_eq!(DeviceName::from_wire(&exact.to_wire()), exact);
    }

    #[test]
    fn wire_stops_at_first_nul() {
        let mut field = [0u8; 12];
        field[..3].copy_from_slice(b"ABC");
        field[5] = b'x';
        assert_eq!(TypeName::from_wire(&field), "ABC");
    }
}
