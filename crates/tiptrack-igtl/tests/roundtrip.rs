//! Every message type through encode → FrameDecoder (odd chunking) → decode, in header versions 1
//! and 2, plus the error paths a receiving service has to count or act on.

use tiptrack_igtl::messages::tdata::tool_type;
use tiptrack_igtl::*;

fn samples() -> Vec<Content> {
    let name = |s: &str| ToolName::new(s).unwrap();
    let mut m = Transform::IDENTITY.matrix;
    m[0][3] = 12.5;
    m[2][1] = -0.5;
    vec![
        Content::Transform(Transform::new(m)),
        Content::Position(Position::new([1.0, -2.0, 3.5], [0.0, 0.6f32 as f64, 0.0, 0.8f32 as f64])),
        Content::Position(Position {
            form: PositionForm::PositionOnly,
            ..Position::new([1.0, 2.0, 3.0], [0.0, 0.0, 0.0, 1.0])
        }),
        Content::TData(TData::default()),
        Content::TData(TData {
            elements: vec![
                TDataElement { name: name("Stylus"), tool_type: tool_type::INSTRUMENT_6D, matrix: m },
                TDataElement {
                    name: name("Reference"),
                    tool_type: tool_type::TRACKER,
                    matrix: Transform::IDENTITY.matrix,
                },
            ],
        }),
        Content::QtData(QtData {
            elements: vec![QtDataElement {
                name: name("Needle"),
                tool_type: 3,
                position: [4.0, 5.0, 6.0],
                quaternion: [0.5, 0.5, 0.5, 0.5],
            }],
        }),
        Content::Status(Status {
            code: 13,
            subcode: -42,
            error_name: ErrorName::new("NotReady").unwrap(),
            message: "tracker warming up".into(),
        }),
        Content::Status(Status::ok()),
        Content::String(StringMessage::text("hello Slicer µ")),
        Content::Sensor(Sensor { status: 0, unit: 0x0001_0000_0000_0000, data: vec![0.1, -3.0, 1e300] }),
        Content::Sensor(Sensor::default()),
        Content::NdArray(NdArray { scalar_type: ScalarType::Float32, size: vec![2, 3], data: vec![0.5, -1.0, 2.0, 0.0, 4.0, 8.0] }),
        Content::NdArray(NdArray::vector(&[250.0, 1e-300, -7.0]).unwrap()),
        Content::Query(Query::GetTransform),
        Content::Query(Query::StartTransform),
        Content::Query(Query::StopTransform),
        Content::Query(Query::RtsTransform(query_rts_error())),
        Content::Query(Query::GetStatus),
        Content::Query(Query::StartStatus),
        Content::Query(Query::StopStatus),
        Content::Query(Query::GetTData),
        Content::Query(Query::StartTData(StartTracking {
            resolution_ms: 50,
            coord_name: CoordName::new("CAMERA").unwrap(),
        })),
        Content::Query(Query::StopTData),
        Content::Query(Query::RtsTData(0)),
        Content::Query(Query::GetQtData),
        Content::Query(Query::StartQtData(StartTracking::default())),
        Content::Query(Query::StopQtData),
        Content::Query(Query::RtsQtData(1)),
        Content::Raw { type_name: TypeName::new("IMAGE").unwrap(), content: vec![1, 2, 3, 4, 5] },
    ]
}

fn query_rts_error() -> u8 {
    tiptrack_igtl::messages::query::RTS_ERROR
}

fn messages() -> Vec<Message> {
    let mut out = Vec::new();
    for (i, content) in samples().into_iter().enumerate() {
        let mut m = Message::new("StylusTipToReference", content).unwrap();
        m.timestamp = Timestamp::from_nanos(1_700_000_000_123_456_789 + i as i64).unwrap();
        out.push(m.clone());
        m.version = 2;
        m.message_id = i as u32;
        m.metadata.push_str("TransformStatus", "OK");
        m.metadata.push(MetaEntry { key: "Blob".into(), encoding: 0, value: vec![0, 255, 7] });
        out.push(m.clone());
        m.metadata = Metadata::new();
        out.push(m);
    }
    out
}

#[test]
fn every_type_round_trips_through_the_frame_decoder() {
    let msgs = messages();
    let stream: Vec<u8> = msgs.iter().flat_map(|m| m.encode().unwrap()).collect();
    for chunk in [1usize, 7, 58, 4096] {
        let mut dec = FrameDecoder::default();
        let mut got = Vec::new();
        for piece in stream.chunks(chunk) {
            dec.push(piece);
            while let Some(frame) = dec.next_frame().unwrap() {
                got.push(Message::decode(&frame).unwrap());
            }
        }
        assert_eq!(got.len(), msgs.len(), "chunk size {chunk}");
        for (g, m) in got.iter().zip(&msgs) {
            assert_eq!(g, m, "chunk size {chunk}");
        }
        assert_eq!(dec.partial_len(), 0);
    }
}

#[test]
fn type_names_on_the_wire() {
    for m in messages() {
        let bytes = m.encode().unwrap();
        let name = TypeName::from_wire(bytes[2..14].try_into().unwrap());
        assert_eq!(name, m.type_name());
        assert!(name.len() <= 12);
    }
    let q = Message::new("x", Content::Query(Query::GetTransform)).unwrap().encode().unwrap();
    assert_eq!(&q[2..14], b"GET_TRANS\0\0\0");
    assert_eq!(q.len(), 58);
}

#[test]
fn bad_crc_is_counted_and_the_stream_continues() {
    let good = Message::new("A", Content::Status(Status::ok())).unwrap();
    let mut bad = good.encode().unwrap();
    let last = bad.len() - 2;
    bad[last] ^= 0x01; // corrupt the body, keep the size
    let mut dec = FrameDecoder::default();
    dec.push(&bad);
    dec.push(&good.encode().unwrap());
    let f1 = dec.next_frame().unwrap().unwrap();
    assert!(matches!(Message::decode(&f1), Err(DecodeError::CrcMismatch { .. })));
    // The caller may still look inside when it chooses to skip the check.
    assert!(Message::decode_with(&f1, CrcCheck::Skip).is_ok());
    let f2 = dec.next_frame().unwrap().unwrap();
    assert_eq!(Message::decode(&f2).unwrap(), good);
    assert!(!dec.is_failed());
}

#[test]
fn oversized_body_is_fatal_before_allocation() {
    let limits = Limits { max_body_size: 1024 };
    let mut dec = FrameDecoder::new(limits);
    let ok = Message::new("A", Content::Query(Query::GetStatus)).unwrap().encode().unwrap();
    let mut huge = Message::new("B", Content::Transform(Transform::IDENTITY)).unwrap().encode_frame().unwrap();
    huge.header.body_size = u64::MAX;
    dec.push(&ok);
    dec.push(&huge.header.encode());
    assert_eq!(dec.body_capacity(), 0);
    dec.push(&[0u8; 10_000]); // discarded: the decoder has failed
    assert!(dec.next_frame().unwrap().is_some(), "frames before the error are still delivered");
    match dec.next_frame() {
        Err(FrameError::BodyTooLarge { body_size, max, type_name, device }) => {
            assert_eq!((body_size, max, type_name.as_str(), device.as_str()), (u64::MAX, 1024, "TRANSFORM", "B"));
        }
        other => panic!("expected BodyTooLarge, got {other:?}"),
    }
    assert!(dec.is_failed());
    assert_eq!(dec.next_frame(), Ok(None));
    assert_eq!(dec.partial_len(), 0);

    // The one-shot path checks the same limit.
    let mut bytes = huge.to_bytes();
    bytes[42..50].copy_from_slice(&(1u64 << 40).to_be_bytes());
    assert_eq!(
        Message::from_bytes(&bytes),
        Err(DecodeError::BodyTooLarge { body_size: 1 << 40, max: DEFAULT_MAX_BODY_SIZE })
    );
}

#[test]
fn unknown_types_and_versions_do_not_kill_the_stream() {
    let raw = Frame {
        header: Header {
            version: 1,
            type_name: TypeName::new("VENDOR_X").unwrap(),
            device_name: DeviceName::new("Dev").unwrap(),
            timestamp: Timestamp::UNSET,
            body_size: 3,
            crc: crc64(b"abc"),
        },
        body: b"abc".to_vec(),
    };
    let m = Message::decode(&raw).unwrap();
    assert_eq!(m.content, Content::Raw { type_name: TypeName::new("VENDOR_X").unwrap(), content: b"abc".to_vec() });
    assert_eq!(m.encode().unwrap(), raw.to_bytes());

    let mut v9 = raw.clone();
    v9.header.version = 9;
    assert_eq!(Message::decode(&v9), Err(DecodeError::UnsupportedVersion(9)));
}

#[test]
fn strict_content_sizes() {
    let frame = |type_name: &str, version: u16, body: Vec<u8>| Frame {
        header: Header {
            version,
            type_name: TypeName::new(type_name).unwrap(),
            device_name: DeviceName::empty(),
            timestamp: Timestamp::UNSET,
            body_size: body.len() as u64,
            crc: crc64(&body),
        },
        body,
    };
    let err = |f: Frame| Message::decode(&f).unwrap_err();
    assert_eq!(
        err(frame("TRANSFORM", 1, vec![0; 52])),
        DecodeError::ContentSize { type_name: "TRANSFORM", expected: 48, actual: 52 }
    );
    assert_eq!(
        err(frame("TDATA", 1, vec![0; 71])),
        DecodeError::ContentNotMultiple { type_name: "TDATA", element: 70, actual: 71 }
    );
    assert_eq!(
        err(frame("QTDATA", 1, vec![0; 49])),
        DecodeError::ContentNotMultiple { type_name: "QTDATA", element: 50, actual: 49 }
    );
    assert_eq!(
        err(frame("GET_TRANS", 1, vec![0])),
        DecodeError::ContentSize { type_name: "GET_TRANS", expected: 0, actual: 1 }
    );
    assert_eq!(
        err(frame("RTS_TDATA", 1, vec![])),
        DecodeError::ContentSize { type_name: "RTS_TDATA", expected: 1, actual: 0 }
    );
    assert_eq!(
        err(frame("STT_TDATA", 1, vec![0; 5])),
        DecodeError::StartTrackingSize { type_name: "TDATA", actual: 5 }
    );
    assert!(matches!(err(frame("TRANSFORM", 2, vec![0; 11])), DecodeError::Truncated { field: "MSG_ID", .. }));
    // Extended header claims more metadata than the body holds.
    let mut body = vec![0, 12, 0, 2, 0, 0, 1, 0, 0, 0, 0, 0];
    body.extend_from_slice(&[0; 48]);
    assert!(matches!(err(frame("TRANSFORM", 2, body)), DecodeError::SectionsExceedBody { meta_size: 256, .. }));
    // STT_TDATA with RESOL only is accepted.
    let m = Message::decode(&frame("STT_TDATA", 1, vec![0, 0, 0, 20])).unwrap();
    assert_eq!(
        m.content,
        Content::Query(Query::StartTData(StartTracking { resolution_ms: 20, coord_name: CoordName::empty() }))
    );
    // Extension bytes in a longer extended header are skipped.
    let mut body = vec![0, 14, 0, 0, 0, 0, 0, 0, 0, 0, 0, 5, 0xAA, 0xBB];
    body.extend_from_slice(&[0; 48]);
    let m = Message::decode(&frame("TRANSFORM", 2, body)).unwrap();
    assert_eq!(
        (m.message_id, m.content),
        (5, Content::Transform(Transform::new([[0.0; 4], [0.0; 4], [0.0; 4], [0.0, 0.0, 0.0, 1.0]])))
    );
}

#[test]
fn encoding_refuses_what_the_wire_cannot_hold() {
    assert!(matches!(
        Message::new("VeryLongStylusTipToReferenceName", Content::Query(Query::GetStatus)),
        Err(EncodeError::NameTooLong { len: 32, max: 20, .. })
    ));
    let mut m = Message::new("A", Content::Status(Status::ok())).unwrap();
    m.metadata.push_str("k", "v");
    assert_eq!(m.encode(), Err(EncodeError::NeedsVersion2 { what: "metadata" }));
    m.version = 3;
    assert_eq!(m.encode(), Err(EncodeError::UnsupportedVersion(3)));
    m.version = 2;
    m.metadata.push_str("", "v");
    assert_eq!(m.encode(), Err(EncodeError::EmptyMetaKey { index: 1 }));
    let s = Message::new("A", Content::Sensor(Sensor { data: vec![0.0; 256], ..Sensor::default() })).unwrap();
    assert!(matches!(s.encode(), Err(EncodeError::TooLarge { field: "SENSOR LARRAY", len: 256, max: 255 })));
}

#[test]
fn from_bytes_checks_exact_length() {
    let bytes = Message::new("A", Content::Transform(Transform::IDENTITY)).unwrap().encode().unwrap();
    assert_eq!(Message::from_bytes(&bytes[..57]), Err(DecodeError::ShortHeader { needed: 58, actual: 57 }));
    assert_eq!(Message::from_bytes(&bytes[..100]), Err(DecodeError::BodySizeMismatch { declared: 48, actual: 42 }));
    let mut longer = bytes.clone();
    longer.push(0);
    assert_eq!(Message::from_bytes(&longer), Err(DecodeError::TrailingBytes { trailing: 1 }));
}
