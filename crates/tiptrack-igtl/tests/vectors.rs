//! Byte-exact vectors, built field by field from the spec (header.md, transform.md,
//! v3_proposal.md) and cross-checked once against pyigtl 0.3.4's `pack()` output, which is kept
//! below as hex.

use tiptrack_igtl::{Content, Message, Metadata, Timestamp, Transform};

/// CRC-64/ECMA-182 bit by bit, independent of the crate's table.
fn crc_bitwise(bytes: &[u8]) -> u64 {
    let mut crc = 0u64;
    for &b in bytes {
        crc ^= (b as u64) << 56;
        for _ in 0..8 {
            crc = if crc & (1 << 63) != 0 { (crc << 1) ^ 0x42F0_E1EB_A9EA_3693 } else { crc << 1 };
        }
    }
    crc
}

fn hex(s: &str) -> Vec<u8> {
    (0..s.len()).step_by(2).map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap()).collect()
}

fn matrix() -> [[f64; 4]; 4] {
    [[1.0, 0.0, 0.0, 10.5], [0.0, 0.0, -1.0, -20.25], [0.0, 1.0, 0.0, 300.0], [0.0, 0.0, 0.0, 1.0]]
}

/// 12 float32, column-major: R11 R21 R31 | R12 R22 R32 | R13 R23 R33 | TX TY TZ.
fn transform_content() -> Vec<u8> {
    let words: [u32; 12] = [
        0x3F80_0000,
        0,
        0, // column 1: (1, 0, 0)
        0,
        0,
        0x3F80_0000, // column 2: (0, 0, 1)
        0,
        0xBF80_0000,
        0, // column 3: (0, -1, 0)
        0x4128_0000,
        0xC1A2_0000,
        0x4396_0000, // 10.5, -20.25, 300
    ];
    words.iter().flat_map(|w| w.to_be_bytes()).collect()
}

fn header(version: u16, body: &[u8]) -> Vec<u8> {
    let mut h = Vec::new();
    h.extend_from_slice(&version.to_be_bytes());
    h.extend_from_slice(b"TRANSFORM\0\0\0");
    h.extend_from_slice(b"StylusToTracker\0\0\0\0\0");
    h.extend_from_slice(&1_700_000_000u32.to_be_bytes()); // seconds
    h.extend_from_slice(&0x8000_0000u32.to_be_bytes()); // + 0.5 s
    h.extend_from_slice(&(body.len() as u64).to_be_bytes());
    h.extend_from_slice(&crc_bitwise(body).to_be_bytes());
    assert_eq!(h.len(), 58);
    h
}

fn message(version: u16) -> Message {
    let mut m = Message::new("StylusToTracker", Content::Transform(Transform::new(matrix()))).unwrap();
    m.version = version;
    m.timestamp = Timestamp::from_nanos(1_700_000_000_500_000_000).unwrap();
    m
}

const PYIGTL_TRANSFORM_V1: &str = "00015452414e53464f524d0000005374796c7573546f547261636b657200000000006553f1008000000000000000000000309f8593de2280342e3f800000000000000000000000000000000000003f80000000000000bf8000000000000041280000c1a2000043960000";
const PYIGTL_TRANSFORM_V2_META: &str = "00025452414e53464f524d0000005374796c7573546f547261636b657200000000006553f10080000000000000000000006e1241ef296123e708000c001200000020000000073f800000000000000000000000000000000000003f80000000000000bf8000000000000041280000c1a20000439600000002000f000300000002000b0003000000045472616e73666f726d5374617475734f4b546f6f6c5175616c697479302e3432";

#[test]
fn transform_v1_is_106_bytes_exactly() {
    let body = transform_content();
    let mut expected = header(1, &body);
    expected.extend_from_slice(&body);
    assert_eq!(expected.len(), 106);
    assert_eq!(&expected[50..58], &0x9F85_93DE_2280_342Eu64.to_be_bytes());

    let encoded = message(1).encode().unwrap();
    assert_eq!(encoded, expected);
    assert_eq!(encoded, hex(PYIGTL_TRANSFORM_V1));

    let decoded = Message::from_bytes(&expected).unwrap();
    assert_eq!(decoded, message(1));
    assert_eq!(decoded.timestamp.to_nanos(), 1_700_000_000_500_000_000);
}

#[test]
fn transform_v2_with_metadata() {
    let content = transform_content();
    // Metadata header: INDEX_COUNT, then (KEY_SIZE, VALUE_ENCODING = 3 US-ASCII, VALUE_SIZE).
    let mut meta_head = vec![0, 2];
    meta_head.extend_from_slice(&[0, 15, 0, 3, 0, 0, 0, 2]); // "TransformStatus" = "OK"
    meta_head.extend_from_slice(&[0, 11, 0, 3, 0, 0, 0, 4]); // "ToolQuality" = "0.42"
    let meta_body = b"TransformStatusOKToolQuality0.42".to_vec();
    // Extended header: EXT_HEADER_SIZE 12, META_HEADER_SIZE 18, META_SIZE 32, MSG_ID 7.
    let mut body = vec![0, 12, 0, 18, 0, 0, 0, 32, 0, 0, 0, 7];
    body.extend_from_slice(&content);
    body.extend_from_slice(&meta_head);
    body.extend_from_slice(&meta_body);
    assert_eq!(body.len(), 12 + 48 + 18 + 32);
    let mut expected = header(2, &body);
    expected.extend_from_slice(&body);

    let mut m = message(2);
    m.message_id = 7;
    let mut meta = Metadata::new();
    meta.push_str("TransformStatus", "OK");
    meta.push_str("ToolQuality", "0.42");
    m.metadata = meta;

    let encoded = m.encode().unwrap();
    assert_eq!(encoded, expected);
    assert_eq!(encoded, hex(PYIGTL_TRANSFORM_V2_META));
    let decoded = Message::from_bytes(&expected).unwrap();
    assert_eq!(decoded, m);
    assert_eq!(decoded.metadata.get_str("TransformStatus"), Some("OK"));
}

#[test]
fn v2_without_metadata_writes_index_count_zero() {
    // As pyigtl does: META_HEADER_SIZE 2 holding INDEX_COUNT = 0, META_SIZE 0.
    let bytes = message(2).encode().unwrap();
    assert_eq!(bytes.len(), 58 + 12 + 48 + 2);
    assert_eq!(&bytes[58..70], &[0, 12, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0]);
    assert_eq!(&bytes[118..], &[0, 0]);
    assert_eq!(Message::from_bytes(&bytes).unwrap(), message(2));
}

const PYIGTL_STRING_V1: &str = "0001535452494e4700000000000054657874000000000000000000000000000000006553f10040000000000000000000001072c6d2b6a1d728aa0003000c68656c6c6f20536c69636572";

#[test]
fn string_v1_matches_pyigtl() {
    let mut m = Message::new("Text", Content::String(tiptrack_igtl::StringMessage::text("hello Slicer"))).unwrap();
    m.timestamp = Timestamp::from_parts(1_700_000_000, 0x4000_0000); // + 0.25 s
    let bytes = m.encode().unwrap();
    assert_eq!(bytes, hex(PYIGTL_STRING_V1));
    assert_eq!(&bytes[58..62], &[0, 3, 0, 12]); // ENCODING 3 (US-ASCII), LENGTH 12
    assert_eq!(u64::from_be_bytes(bytes[50..58].try_into().unwrap()), crc_bitwise(&bytes[58..]));
}
