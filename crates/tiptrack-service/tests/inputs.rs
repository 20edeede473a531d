//! POSITION, QTDATA and TDATA from a loopback peer standing in for PlusServer (our codec on the
//! sending side; pyigtl's "POSITION" is not the spec's, see tests/test_service_pyigtl.py): each
//! message, or each element, is mapped by its device or tool name to the configured sensor, a
//! quaternion gives the orientation, and a malformed element is counted for its sensor while the
//! other elements and messages keep working.

mod common;

use std::io::Write;
use std::net::TcpListener;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use common::{named, TestClient};
use tiptrack_igtl::{Content, Message, Position, QtData, QtDataElement, TData, TDataElement, Timestamp, ToolName};
use tiptrack_service::{spawn, SensorConfig, SensorKind, ServeOptions, ServiceConfig};

const H: f64 = std::f64::consts::FRAC_1_SQRT_2;
/// 90° about z, (x, y, z, w).
const QUARTER_TURN_Z: [f64; 4] = [0.0, 0.0, H, H];

fn utc_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as i64
}

fn stamped(device: &str, content: Content) -> Vec<u8> {
    let mut m = Message::new(device, content).unwrap();
    m.timestamp = Timestamp::from_nanos(utc_ns()).unwrap();
    m.encode().unwrap()
}

fn qt(name: &str, position: [f64; 3], quaternion: [f64; 4]) -> QtDataElement {
    QtDataElement { name: ToolName::new(name).unwrap(), tool_type: 2, position, quaternion }
}

#[test]
fn position_qtdata_and_tdata_feed_their_sensors() {
    // The stylus's tip is 100 mm along its z; turned 90° about z that stays +z in the tracker.
    let mut stylus = SensorConfig::new("stylus", "StylusToTracker", SensorKind::Optical);
    stylus.tip_offset_mm = [0.0, 0.0, 100.0];
    let probe = SensorConfig::new("probe", "ProbeToTracker", SensorKind::Optical);
    let needle = SensorConfig::new("needle", "NeedleToTracker", SensorKind::Optical);
    let plus = TcpListener::bind("127.0.0.1:0").unwrap();
    let mut config = ServiceConfig::with_sensors(vec![stylus, probe, needle]);
    config.connect = vec![plus.local_addr().unwrap().to_string()];
    config.listen = "127.0.0.1:0".into();
    config.log = false;
    let service = spawn(config, ServeOptions { keep_outputs: true, ..Default::default() }).unwrap();
    let (mut upstream, _) = plus.accept().unwrap();
    let mut slicer = TestClient::connect(service.listen_addr(), true);

    // 40 rounds at 50 Hz: the stylus by POSITION; the probe (at the stylus tip) and, every 4th
    // round, a stylus element with a quaternion of norm 2 by QTDATA; the needle by TDATA, every
    // 4th round with a NaN in its matrix.
    let start = Instant::now();
    let rounds = 40;
    for k in 0..rounds {
        let x = 10.0 + 0.5 * k as f64;
        upstream.write_all(&stamped("StylusToTracker", Content::Position(Position::new([x, 20.0, 30.0], QUARTER_TURN_Z)))).unwrap();
        let mut elements = vec![qt("ProbeToTracker", [x, 20.0, 130.0], QUARTER_TURN_Z), qt("NotConfigured", [0.0; 3], QUARTER_TURN_Z)];
        if k % 4 == 0 {
            elements.push(qt("StylusToTracker", [x, 20.0, 30.0], [0.0, 0.0, 0.0, 2.0]));
        }
        upstream.write_all(&stamped("TrackerData", Content::QtData(QtData { elements }))).unwrap();
        let x_needle = if k % 4 == 0 { f64::NAN } else { x };
        let needle = [[0.0, -1.0, 0.0, x_needle], [1.0, 0.0, 0.0, 20.0], [0.0, 0.0, 1.0, 130.0], [0.0, 0.0, 0.0, 1.0]];
        let element = TDataElement { name: ToolName::new("NeedleToTracker").unwrap(), tool_type: 2, matrix: needle };
        upstream.write_all(&stamped("TrackerData", Content::TData(TData { elements: vec![element] }))).unwrap();
        std::thread::sleep((start + Duration::from_millis(20 * (k + 1))).saturating_duration_since(Instant::now()));
    }
    let got = slicer.collect(Duration::from_secs(2), |m| named(m, "stylusStatus").count() >= 2);
    service.stop();
    let s = service.join().unwrap();

    let counts = |k: usize| {
        let c = &s.sensors[k].counters;
        (c.received, c.valid, c.malformed)
    };
    let bad = (rounds as u64).div_ceil(4);
    assert_eq!(counts(0), (rounds as u64 + bad, rounds as u64, bad), "stylus: every POSITION, the bad QTDATA elements counted");
    assert_eq!(counts(1), (rounds as u64, rounds as u64, 0), "probe: every QTDATA element");
    assert_eq!(counts(2), (rounds as u64, rounds as u64 - bad, bad), "needle: TDATA, the NaN ones counted");
    let conn = s.connections.values().next().unwrap();
    assert_eq!((conn.unknown_device, conn.malformed), (rounds as u64, 0), "{conn:?}");

    // The fused tip: all three at the same point, turned 90° about z (the quaternion's).
    let last = s.outputs.last().expect("fused outputs");
    let m = last.tip_to_reference;
    assert!((m[0][1] + 1.0).abs() < 1e-6 && (m[1][0] - 1.0).abs() < 1e-6 && (m[2][2] - 1.0).abs() < 1e-6, "{m:?}");
    let x_end = 10.0 + 0.5 * (rounds - 1) as f64;
    assert!((m[0][3] - x_end).abs() < 1.0 && (m[1][3] - 20.0).abs() < 0.5 && (m[2][3] - 130.0).abs() < 0.5, "{m:?}");
    assert_eq!(last.sources.len(), 3, "all three sensors fused: {:?}", last.sources);
    let status = named(&got, "stylusStatus").last().expect("a status for the stylus");
    let Content::String(text) = &status.content else { panic!("status is a STRING") };
    let j: serde_json::Value = serde_json::from_str(text.as_str().unwrap()).unwrap();
    assert!(j["malformed"].as_u64().unwrap() > 0 && j["clock"]["source"] == "configured", "{j}");
}
