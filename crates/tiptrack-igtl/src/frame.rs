//! Splitting a byte stream into frames (58-byte header + BODY_SIZE bytes). Spec: header.md.
//!
//! `FrameDecoder` is sans-IO: `push` whatever the transport delivered, then call `next_frame`
//! until it returns `Ok(None)`. It never allocates more than `Limits::max_body_size` for a body,
//! because BODY_SIZE is checked on the 58-byte header before any body byte is stored, and the
//! body buffer grows only as bytes actually arrive.

use crate::crc::crc64;
use crate::error::{DecodeError, FrameError};
use crate::header::{Header, HEADER_SIZE};
use std::collections::VecDeque;

/// 16 MiB: far above any tracking message, small enough that one hostile header cannot exhaust
/// memory. Raise it (per connection) only for IMAGE/VIDEO streams.
pub const DEFAULT_MAX_BODY_SIZE: u64 = 16 * 1024 * 1024;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// Largest BODY_SIZE accepted; a larger one is a fatal `FrameError::BodyTooLarge`.
    pub max_body_size: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Limits { max_body_size: DEFAULT_MAX_BODY_SIZE }
    }
}

/// One message as framed on the wire, not yet interpreted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub header: Header,
    pub body: Vec<u8>,
}

impl Frame {
    pub fn computed_crc(&self) -> u64 {
        crc64(&self.body)
    }

    /// A mismatch is per-frame: count it; the stream is still in sync.
    pub fn verify_crc(&self) -> Result<(), DecodeError> {
        let computed = self.computed_crc();
        if computed != self.header.crc {
            return Err(DecodeError::CrcMismatch { in_header: self.header.crc, computed });
        }
        Ok(())
    }

    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_SIZE + self.body.len());
        out.extend_from_slice(&self.header.encode());
        out.extend_from_slice(&self.body);
        out
    }
}

/// Incremental frame splitter.
///
/// After `next_frame` has returned a `FrameError` the decoder is failed: it discards all further
/// input and returns `Ok(None)`. The caller must close the connection, since the position of the
/// next header cannot be known.
#[derive(Debug)]
pub struct FrameDecoder {
    limits: Limits,
    header_buf: [u8; HEADER_SIZE],
    header_len: usize,
    /// Header of the frame whose body is being collected.
    pending: Option<Header>,
    body: Vec<u8>,
    ready: VecDeque<Frame>,
    error: Option<FrameError>,
    failed: bool,
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new(Limits::default())
    }
}

impl FrameDecoder {
    pub fn new(limits: Limits) -> Self {
        FrameDecoder {
            limits,
            header_buf: [0; HEADER_SIZE],
            header_len: 0,
            pending: None,
            body: Vec::new(),
            ready: VecDeque::new(),
            error: None,
            failed: false,
        }
    }

    pub fn limits(&self) -> Limits {
        self.limits
    }

    /// Feed bytes in any chunking. Complete frames queue up for `next_frame`; the queue holds
    /// only bytes the caller pushed, so pop after every push to keep memory flat.
    pub fn push(&mut self, mut bytes: &[u8]) {
        while !bytes.is_empty() && !self.failed {
            match self.pending {
                None => {
                    let take = (HEADER_SIZE - self.header_len).min(bytes.len());
                    self.header_buf[self.header_len..self.header_len + take].copy_from_slice(&bytes[..take]);
                    self.header_len += take;
                    bytes = &bytes[take..];
                    if self.header_len == HEADER_SIZE {
                        self.start_body();
                    }
                }
                Some(h) => {
                    let remaining = (h.body_size as usize) - self.body.len();
                    let take = remaining.min(bytes.len());
                    self.grow_body(h.body_size as usize, take);
                    self.body.extend_from_slice(&bytes[..take]);
                    bytes = &bytes[take..];
                    if self.body.len() as u64 == h.body_size {
                        self.finish_frame(h);
                    }
                }
            }
        }
    }

    /// The next complete frame, `Ok(None)` if more bytes are needed, or the fatal framing error
    /// (reported once, after the frames that preceded it).
    pub fn next_frame(&mut self) -> Result<Option<Frame>, FrameError> {
        if let Some(f) = self.ready.pop_front() {
            return Ok(Some(f));
        }
        match self.error.take() {
            Some(e) => Err(e),
            None => Ok(None),
        }
    }

    /// True once a framing error has occurred; the connection must be closed.
    pub fn is_failed(&self) -> bool {
        self.failed
    }

    /// Bytes held for the frame in progress (header part plus body part).
    pub fn partial_len(&self) -> usize {
        if self.pending.is_some() {
            HEADER_SIZE + self.body.len()
        } else {
            self.header_len
        }
    }

    /// Capacity of the in-progress body buffer; never exceeds `max_body_size`.
    pub fn body_capacity(&self) -> usize {
        self.body.capacity()
    }

    fn start_body(&mut self) {
        let h = Header::decode(&self.header_buf);
        self.header_len = 0;
        if h.body_size > self.limits.max_body_size {
            self.failed = true;
            self.error = Some(FrameError::BodyTooLarge {
                body_size: h.body_size,
                max: self.limits.max_body_size,
                type_name: h.type_name.to_string(),
                device: h.device_name.to_string(),
            });
            return;
        }
        if h.body_size == 0 {
            self.finish_frame(h);
        } else {
            self.pending = Some(h);
        }
    }

    /// Doubling growth (amortised O(1) per byte even when fed one byte at a time) capped at the
    /// declared size, so capacity never exceeds BODY_SIZE ≤ max_body_size.
    fn grow_body(&mut self, body_size: usize, take: usize) {
        let need = self.body.len() + take;
        if need > self.body.capacity() {
            let target = need.max(self.body.capacity() * 2).max(4096).min(body_size);
            self.body.reserve_exact(target - self.body.len());
        }
    }

    fn finish_frame(&mut self, header: Header) {
        self.pending = None;
        let body = std::mem::take(&mut self.body);
        self.ready.push_back(Frame { header, body });
    }
}
