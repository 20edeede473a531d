//! Framing of one TCP stream that keeps every message's exact bytes.
//!
//! `FrameDecoder` (tiptrack-igtl) decides the frame boundaries and enforces the size limit; it
//! hands back the decoded header, whose re-encoding would drop padding bytes after a name's NUL.
//! Recordings must be lossless, so this keeps a mirror of the stream and cuts each frame's raw
//! bytes from it: the decoder consumes the stream in order without skipping, so frame k is the
//! next 58 + BODY_SIZE mirrored bytes.

use std::collections::VecDeque;

use tiptrack_igtl::{Frame, FrameDecoder, FrameError, Limits, HEADER_SIZE};

pub struct RawFramer {
    decoder: FrameDecoder,
    mirror: VecDeque<u8>,
}

impl RawFramer {
    pub fn new(limits: Limits) -> Self {
        RawFramer { decoder: FrameDecoder::new(limits), mirror: VecDeque::new() }
    }

    pub fn push(&mut self, bytes: &[u8]) {
        if !self.decoder.is_failed() {
            self.mirror.extend(bytes);
            self.decoder.push(bytes);
        }
    }

    /// The next complete message's raw bytes (header + body), `Ok(None)` when more input is
    /// needed, or the fatal framing error.
    pub fn next_raw(&mut self) -> Result<Option<Vec<u8>>, FrameError> {
        match self.decoder.next_frame()? {
            Some(frame) => {
                let n = HEADER_SIZE + frame.body.len();
                Ok(Some(self.mirror.drain(..n).collect()))
            }
            None => {
                // Keep only the bytes of the frame in progress.
                let keep = self.decoder.partial_len();
                let drop = self.mirror.len().saturating_sub(keep);
                self.mirror.drain(..drop);
                Ok(None)
            }
        }
    }
}

/// Rebuild a frame from raw bytes cut by `RawFramer` (or read back from a recording).
pub fn frame_of(raw: &[u8]) -> Option<Frame> {
    let head = raw.first_chunk::<HEADER_SIZE>()?;
    let header = tiptrack_igtl::Header::decode(head);
    Some(Frame { header, body: raw[HEADER_SIZE..].to_vec() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use tiptrack_igtl::{Content, Message, Transform};

    #[test]
    fn raw_bytes_survive_any_chunking_including_padding() {
        let mut a = Message::new("StylusToTracker", Content::Transform(Transform::IDENTITY)).unwrap().encode().unwrap();
        // Garbage after the name's NUL: a decoded header would not reproduce it.
        a[14 + 17] = b'x';
        let b = Message::new("EM", Content::Transform(Transform::IDENTITY)).unwrap().encode().unwrap();
        let stream: Vec<u8> = [a.clone(), b.clone(), a.clone()].concat();
        for chunk in [1, 7, 58, 106, 1000] {
            let mut f = RawFramer::new(Limits::default());
            let mut out = Vec::new();
            for c in stream.chunks(chunk) {
                f.push(c);
                while let Some(raw) = f.next_raw().unwrap() {
                    out.push(raw);
                }
            }
            assert_eq!(out, vec![a.clone(), b.clone(), a.clone()], "chunk {chunk}");
            assert!(f.mirror.is_empty());
        }
    }

    #[test]
    fn oversized_header_is_fatal() {
        let mut big = Message::new("X", Content::Transform(Transform::IDENTITY)).unwrap().encode().unwrap();
        big[42..50].copy_from_slice(&(1u64 << 40).to_be_bytes());
        let mut f = RawFramer::new(Limits { max_body_size: 1024 });
        f.push(&big);
        assert!(matches!(f.next_raw(), Err(FrameError::BodyTooLarge { .. })));
    }
}
