//! Shared fuzz harness: used by `tests/fuzz.rs` (bounded, runs in the test suite) and by
//! `examples/fuzz.rs` (≥ 1 M inputs). Deterministic: a seed fully determines every input.
#![allow(dead_code)]

use tiptrack_igtl::messages::tdata::tool_type;
use tiptrack_igtl::*;

/// splitmix64: tiny, seedable, good enough to drive mutations.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

/// Limit used while fuzzing: small, so that mutated sizes cross it often.
pub const FUZZ_LIMITS: Limits = Limits { max_body_size: 2048 };

/// Valid encoded messages of every type, header versions 1 and 2.
pub fn corpus() -> Vec<Vec<u8>> {
    let name = |s: &str| ToolName::new(s).unwrap();
    let m = Transform::IDENTITY.matrix;
    let contents = vec![
        Content::Transform(Transform::IDENTITY),
        Content::NdArray(NdArray { scalar_type: ScalarType::Int16, size: vec![2, 2], data: vec![1.0, -2.0, 3.0, 4.0] }),
        Content::NdArray(NdArray::vector(&[250.0, 260.0, 270.0, 280.0]).unwrap()),
        Content::Position(Position::new([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0])),
        Content::Position(Position {
            form: PositionForm::Quaternion3,
            ..Position::new([1.0, 2.0, 3.0], [0.5, 0.5, 0.5, 0.5])
        }),
        Content::TData(TData {
            elements: vec![TDataElement { name: name("Stylus"), tool_type: tool_type::INSTRUMENT_6D, matrix: m }; 2],
        }),
        Content::QtData(QtData {
            elements: vec![QtDataElement {
                name: name("Ref"),
                tool_type: 1,
                position: [1.0; 3],
                quaternion: [0.0, 0.0, 0.0, 1.0],
            }],
        }),
        Content::Status(Status {
            code: 1,
            subcode: 5,
            error_name: ErrorName::new("E").unwrap(),
            message: "fine".into(),
        }),
        Content::String(StringMessage::text("hello")),
        Content::Sensor(Sensor { status: 0, unit: 1, data: vec![1.0, 2.0] }),
        Content::Query(Query::GetTransform),
        Content::Query(Query::StartTData(StartTracking {
            resolution_ms: 20,
            coord_name: CoordName::new("CAMERA").unwrap(),
        })),
        Content::Query(Query::RtsQtData(0)),
        Content::Raw { type_name: TypeName::new("IMAGE").unwrap(), content: vec![9; 40] },
    ];
    let mut out = Vec::new();
    for c in contents {
        let mut msg = Message::new("StylusToTracker", c).unwrap();
        msg.timestamp = Timestamp::from_parts(1_700_000_000, 0x1234_5678);
        out.push(msg.encode().unwrap());
        msg.version = 2;
        msg.message_id = 3;
        msg.metadata.push_str("TransformStatus", "OK");
        msg.metadata.push_str("ToolQuality", "0.42");
        out.push(msg.encode().unwrap());
    }
    out
}

const INTERESTING: [u64; 14] = [0, 1, 2, 11, 12, 13, 18, 30, 48, 70, 0xFF, 0xFFFF, 0xFFFF_FFFF, u64::MAX];

/// One fuzz input: random bytes or a mutated concatenation of valid frames.
pub fn make_input(rng: &mut Rng, corpus: &[Vec<u8>]) -> Vec<u8> {
    if rng.chance(4) {
        let n = rng.below(300);
        return (0..n).map(|_| rng.next() as u8).collect();
    }
    let mut buf = Vec::new();
    for _ in 0..1 + rng.below(3) {
        buf.extend_from_slice(&corpus[rng.below(corpus.len())]);
    }
    for _ in 0..1 + rng.below(6) {
        if buf.is_empty() {
            break;
        }
        let at = rng.below(buf.len());
        match rng.below(7) {
            0 => buf[at] ^= 1 << rng.below(8),
            1 => buf[at] = rng.next() as u8,
            2 => {
                // Overwrite a big-endian field of 2, 4 or 8 bytes with an edge value.
                let width = [2usize, 4, 8][rng.below(3)];
                let v = INTERESTING[rng.below(INTERESTING.len())].to_be_bytes();
                for (i, b) in v[8 - width..].iter().enumerate() {
                    if let Some(slot) = buf.get_mut(at + i) {
                        *slot = *b;
                    }
                }
            }
            3 => buf.truncate(at),
            4 => {
                let extra: Vec<u8> = (0..rng.below(16)).map(|_| rng.next() as u8).collect();
                buf.splice(at..at, extra);
            }
            5 => {
                let end = (at + rng.below(16)).min(buf.len());
                buf.drain(at..end);
            }
            _ => {
                // Header fields of the first frame: version, BODY_SIZE.
                if buf.len() >= 58 {
                    if rng.chance(2) {
                        buf[0..2].copy_from_slice(&[0, rng.below(4) as u8]);
                    } else {
                        let v = INTERESTING[rng.below(INTERESTING.len())];
                        buf[42..50].copy_from_slice(&v.to_be_bytes());
                    }
                }
            }
        }
    }
    // Half the time make the whole input one frame with a correct size and CRC, so that the
    // content decoders (not just the CRC check) see the mutated bytes.
    if buf.len() >= 58 && rng.chance(2) {
        let body_len = (buf.len() - 58) as u64;
        buf[42..50].copy_from_slice(&body_len.to_be_bytes());
        let crc = crc64(&buf[58..]);
        buf[50..58].copy_from_slice(&crc.to_be_bytes());
    }
    buf
}

#[derive(Debug, Default, Clone, Copy)]
pub struct Stats {
    pub inputs: u64,
    pub bytes: u64,
    pub frames: u64,
    pub decoded: u64,
    pub decode_errors: u64,
    pub crc_errors: u64,
    pub framing_errors: u64,
}

/// Feed `input` in random chunks and check every invariant; panics (with the input) on a
/// violation.
pub fn run_one(input: &[u8], rng: &mut Rng, limits: Limits, stats: &mut Stats) {
    stats.inputs += 1;
    stats.bytes += input.len() as u64;
    let mut dec = FrameDecoder::new(limits);
    let mut rest = input;
    let mut framed = 0usize;
    while !rest.is_empty() {
        let n = (1 + rng.below(80)).min(rest.len());
        dec.push(&rest[..n]);
        rest = &rest[n..];
        assert!(dec.body_capacity() as u64 <= limits.max_body_size, "body buffer above limit for {input:02x?}");
        loop {
            match dec.next_frame() {
                Ok(Some(frame)) => {
                    framed += 58 + frame.body.len();
                    check_frame(&frame, limits, stats, input);
                }
                Ok(None) => break,
                Err(FrameError::BodyTooLarge { body_size, max, .. }) => {
                    assert!(body_size > max);
                    stats.framing_errors += 1;
                    assert!(dec.is_failed());
                    break;
                }
            }
        }
    }
    if !dec.is_failed() {
        assert_eq!(framed + dec.partial_len(), input.len(), "bytes lost for {input:02x?}");
    }
}

fn check_frame(frame: &Frame, limits: Limits, stats: &mut Stats, input: &[u8]) {
    stats.frames += 1;
    assert_eq!(frame.body.len() as u64, frame.header.body_size);
    assert!(frame.header.body_size <= limits.max_body_size);
    let skipped = Message::decode_with(frame, CrcCheck::Skip);
    match Message::decode(frame) {
        Err(DecodeError::CrcMismatch { .. }) => stats.crc_errors += 1,
        // Compared through Debug because decoded floats may be NaN.
        other => {
            assert_eq!(format!("{other:?}"), format!("{skipped:?}"), "CRC check changed the result for {input:02x?}")
        }
    }
    match skipped {
        Ok(m) => {
            stats.decoded += 1;
            // Anything we accept we can re-emit, and the re-emitted bytes are a fixed point.
            let once = m.encode().unwrap_or_else(|e| panic!("re-encode failed: {e} for {input:02x?}"));
            let again = Message::from_bytes(&once).unwrap_or_else(|e| panic!("re-decode failed: {e} for {input:02x?}"));
            assert_eq!(again.encode().unwrap(), once, "not a fixed point for {input:02x?}");
        }
        Err(_) => stats.decode_errors += 1,
    }
}
