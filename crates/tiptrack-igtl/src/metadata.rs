//! Version-2 metadata: an ordered list of (key, value encoding, value bytes).
//! Spec: v3_proposal.md "Metadata": header INDEX_COUNT u16, then per entry KEY_SIZE u16,
//! VALUE_ENCODING u16 (IANA MIBenum), VALUE_SIZE u32; body: key then value bytes, per entry.
//!
//! Order is kept as received (the C++ library sends keys sorted, pyigtl in insertion order), and
//! duplicate keys are kept too; lookups return the first match.

use crate::error::{DecodeError, EncodeError};
use crate::wire::Reader;

/// IANA MIBenum for US-ASCII, the spec's default value encoding.
pub const ENCODING_US_ASCII: u16 = 3;
/// IANA MIBenum for UTF-8.
pub const ENCODING_UTF8: u16 = 106;

/// Bytes per entry in the metadata header.
const ENTRY_HEADER_SIZE: usize = 8;
/// META_HEADER_SIZE is a u16, so (65535 - 2) / 8 entries is the most that can be described.
pub const MAX_ENTRIES: usize = (u16::MAX as usize - 2) / ENTRY_HEADER_SIZE;

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MetaEntry {
    pub key: String,
    /// IANA MIBenum of `value` (3 US-ASCII, 106 UTF-8, …).
    pub encoding: u16,
    pub value: Vec<u8>,
}

impl MetaEntry {
    /// The value as text, if it is declared US-ASCII or UTF-8 and is valid UTF-8.
    pub fn value_str(&self) -> Option<&str> {
        match self.encoding {
            ENCODING_US_ASCII | ENCODING_UTF8 => std::str::from_utf8(&self.value).ok(),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Metadata {
    entries: Vec<MetaEntry>,
}

impl Metadata {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, entry: MetaEntry) {
        self.entries.push(entry);
    }

    /// Append a text value, tagged US-ASCII when it is ASCII and UTF-8 otherwise.
    pub fn push_str(&mut self, key: &str, value: &str) {
        self.entries.push(text_entry(key, value));
    }

    /// Replace the first entry with this key, or append one.
    pub fn set_str(&mut self, key: &str, value: &str) {
        match self.entries.iter_mut().find(|e| e.key == key) {
            Some(e) => *e = text_entry(key, value),
            None => self.push_str(key, value),
        }
    }

    pub fn get(&self, key: &str) -> Option<&MetaEntry> {
        self.entries.iter().find(|e| e.key == key)
    }

    pub fn get_str(&self, key: &str) -> Option<&str> {
        self.get(key).and_then(MetaEntry::value_str)
    }

    pub fn entries(&self) -> &[MetaEntry] {
        &self.entries
    }

    pub fn iter(&self) -> std::slice::Iter<'_, MetaEntry> {
        self.entries.iter()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Returns (metadata header, metadata body). An empty list still writes INDEX_COUNT = 0, as
    /// pyigtl and the C++ library do.
    pub(crate) fn encode(&self) -> Result<(Vec<u8>, Vec<u8>), EncodeError> {
        let n = self.entries.len();
        if n > MAX_ENTRIES {
            return Err(EncodeError::TooLarge {
                field: "metadata entry count",
                len: n as u64,
                max: MAX_ENTRIES as u64,
            });
        }
        let mut head = Vec::with_capacity(2 + n * ENTRY_HEADER_SIZE);
        let mut body = Vec::new();
        head.extend_from_slice(&(n as u16).to_be_bytes());
        for (index, e) in self.entries.iter().enumerate() {
            if e.key.is_empty() {
                return Err(EncodeError::EmptyMetaKey { index });
            }
            let klen = e.key.len();
            if klen > u16::MAX as usize {
                return Err(EncodeError::TooLarge {
                    field: "metadata KEY_SIZE",
                    len: klen as u64,
                    max: u16::MAX as u64,
                });
            }
            let vlen = e.value.len();
            if vlen as u64 > u32::MAX as u64 {
                return Err(EncodeError::TooLarge {
                    field: "metadata VALUE_SIZE",
                    len: vlen as u64,
                    max: u32::MAX as u64,
                });
            }
            head.extend_from_slice(&(klen as u16).to_be_bytes());
            head.extend_from_slice(&e.encoding.to_be_bytes());
            head.extend_from_slice(&(vlen as u32).to_be_bytes());
            body.extend_from_slice(e.key.as_bytes());
            body.extend_from_slice(&e.value);
        }
        if body.len() as u64 > u32::MAX as u64 {
            return Err(EncodeError::TooLarge { field: "META_SIZE", len: body.len() as u64, max: u32::MAX as u64 });
        }
        Ok((head, body))
    }

    /// `head` and `body` are exactly META_HEADER_SIZE and META_SIZE bytes.
    pub(crate) fn decode(head: &[u8], body: &[u8]) -> Result<Metadata, DecodeError> {
        if head.is_empty() {
            // Some senders write META_HEADER_SIZE = 0 for "no metadata"; then META_SIZE must be 0.
            if !body.is_empty() {
                return Err(DecodeError::MetaSizeMismatch { meta_size: body.len() as u32, sum: 0 });
            }
            return Ok(Metadata::new());
        }
        let mut r = Reader::new(head);
        let count = r.u16("INDEX_COUNT")?;
        let expected = 2 + ENTRY_HEADER_SIZE as u32 * count as u32;
        if head.len() as u32 != expected {
            return Err(DecodeError::MetaHeaderSize {
                meta_header_size: head.len() as u16,
                index_count: count,
                expected,
            });
        }
        // Check the declared sizes against META_SIZE before slicing anything.
        let mut sizes = Vec::with_capacity(count as usize);
        let mut sum = 0u64;
        for _ in 0..count {
            let k = r.u16("KEY_SIZE")? as usize;
            let enc = r.u16("VALUE_ENCODING")?;
            let v = r.u32("VALUE_SIZE")? as usize;
            sum += k as u64 + v as u64;
            sizes.push((k, enc, v));
        }
        if sum != body.len() as u64 {
            return Err(DecodeError::MetaSizeMismatch { meta_size: body.len() as u32, sum });
        }
        let mut r = Reader::new(body);
        let mut entries = Vec::with_capacity(sizes.len());
        for (index, (k, encoding, v)) in sizes.into_iter().enumerate() {
            if k == 0 {
                // Rejected on both sides so that every decoded message re-encodes.
                return Err(DecodeError::EmptyMetaKey { index });
            }
            let key = std::str::from_utf8(r.take(k, "metadata key")?)
                .map_err(|_| DecodeError::MetaKeyNotUtf8 { index })?
                .to_owned();
            let value = r.take(v, "metadata value")?.to_vec();
            entries.push(MetaEntry { key, encoding, value });
        }
        Ok(Metadata { entries })
    }
}

fn text_entry(key: &str, value: &str) -> MetaEntry {
    let encoding = if value.is_ascii() { ENCODING_US_ASCII } else { ENCODING_UTF8 };
    MetaEntry { key: key.to_owned(), encoding, value: value.as_bytes().to_vec() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_keeps_order_and_sizes() {
        let mut m = Metadata::new();
        m.push_str("TransformStatus", "OK");
        m.push_str("ToolQuality", "0.42");
        m.push_str("Ünïcode", "µm");
        let (h, b) = m.encode().unwrap();
        assert_eq!(h.len(), 2 + 3 * 8);
        assert_eq!(Metadata::decode(&h, &b).unwrap(), m);
        assert_eq!(m.get("Ünïcode").unwrap().encoding, ENCODING_UTF8);
        assert_eq!(m.get_str("TransformStatus"), Some("OK"));
        m.set_str("TransformStatus", "INVALID");
        assert_eq!(m.get_str("TransformStatus"), Some("INVALID"));
        assert_eq!(m.len(), 3);
    }

    #[test]
    fn inconsistent_sizes_are_errors() {
        let mut m = Metadata::new();
        m.push_str("k", "v");
        let (h, b) = m.encode().unwrap();
        assert!(matches!(Metadata::decode(&h, &b[..1]), Err(DecodeError::MetaSizeMismatch { meta_size: 1, sum: 2 })));
        assert!(matches!(Metadata::decode(&h[..9], &b), Err(DecodeError::MetaHeaderSize { .. })));
        assert_eq!(Metadata::decode(&[], &[]).unwrap(), Metadata::new());
        assert!(Metadata::decode(&[], &b).is_err());
    }
}
