//! Helpers shared by the integration tests: a short simulated session and a blocking
//! OpenIGTLink test client.

#![allow(dead_code)]

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpStream};
use std::path::PathBuf;
use std::time::{Duration, Instant};

use tiptrack_igtl::{FrameDecoder, Message};
use tiptrack_sim::{Recording, Scenario};

/// A nominal session cut to `seconds`, so a real-time test takes that long.
pub fn short_recording(seconds: f64, seed: u64) -> Recording {
    let mut sc = Scenario::builtin("nominal").unwrap();
    sc.duration_s = seconds;
    sc.validate().unwrap();
    tiptrack_sim::simulate(&sc, seed)
}

pub fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("tiptrack-service-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

pub struct TestClient {
    pub stream: TcpStream,
    decoder: FrameDecoder,
}

impl TestClient {
    pub fn connect(addr: SocketAddr, v2: bool) -> TestClient {
        let mut stream = TcpStream::connect_timeout(&addr, Duration::from_secs(2)).unwrap();
        stream.set_read_timeout(Some(Duration::from_millis(50))).unwrap();
        if v2 {
            stream.write_all(&tiptrack_service::client::hello()).unwrap();
        }
        TestClient { stream, decoder: FrameDecoder::default() }
    }

    /// Messages received within `within`, stopping early once `until` holds for the list.
    pub fn collect(&mut self, within: Duration, until: impl Fn(&[Message]) -> bool) -> Vec<Message> {
        let end = Instant::now() + within;
        let mut out = Vec::new();
        let mut buf = [0u8; 8192];
        while Instant::now() < end && !until(&out) {
            match self.stream.read(&mut buf) {
                Ok(0) => break,
                Ok(n) => {
                    self.decoder.push(&buf[..n]);
                    while let Some(f) = self.decoder.next_frame().unwrap() {
                        out.push(Message::decode(&f).unwrap());
                    }
                }
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(_) => break,
            }
        }
        out
    }

    /// True if the server closed the connection within `within`.
    pub fn closed_within(&mut self, within: Duration) -> bool {
        let end = Instant::now() + within;
        let mut buf = [0u8; 8192];
        while Instant::now() < end {
            match self.stream.read(&mut buf) {
                Ok(0) => return true,
                Ok(_) => {}
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
                Err(_) => return true,
            }
        }
        false
    }
}

pub fn named<'a>(msgs: &'a [Message], device: &'a str) -> impl Iterator<Item = &'a Message> + 'a {
    msgs.iter().filter(move |m| m.device_name.as_bytes() == device.as_bytes())
}

/// A pose on a slow circle at `t_ns` (reference ns), so trackers see motion.
pub fn circle(t_ns: i64) -> [[f64; 4]; 4] {
    let s = t_ns as f64 * 1e-9;
    let mut m = tiptrack_igtl::Transform::IDENTITY.matrix;
    m[0][3] = 50.0 * s.sin();
    m[1][3] = 30.0 * s.cos();
    m[2][3] = 100.0;
    m
}

/// A TRANSFORM of `device`, stamped `stamp_ns`.
pub fn transform(device: &str, stamp_ns: i64, m: [[f64; 4]; 4]) -> Vec<u8> {
    let mut msg = Message::new(device, tiptrack_igtl::Content::Transform(tiptrack_igtl::Transform::new(m))).unwrap();
    msg.timestamp = tiptrack_igtl::Timestamp::from_nanos(stamp_ns).unwrap();
    msg.encode().unwrap()
}

/// A PlusServer played by the test itself, byte by byte: what it sends and when it goes quiet or
/// away is up to the test.
pub struct FakePlus {
    pub listener: std::net::TcpListener,
}

impl FakePlus {
    pub fn bind() -> FakePlus {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        FakePlus { listener }
    }

    pub fn addr(&self) -> String {
        self.listener.local_addr().unwrap().to_string()
    }

    /// The service's next connection (within `within`), its v2 hello read.
    pub fn accept(&self, within: Duration) -> TcpStream {
        self.listener.set_nonblocking(true).unwrap();
        let end = Instant::now() + within;
        loop {
            match self.listener.accept() {
                Ok((mut s, _)) => {
                    s.set_nonblocking(false).unwrap();
                    s.set_nodelay(true).unwrap();
                    s.set_read_timeout(Some(Duration::from_millis(500))).unwrap();
                    let mut hello = [0u8; 256];
                    let _ = s.read(&mut hello);
                    return s;
                }
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock && Instant::now() < end => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                Err(e) => panic!("the service did not connect within {within:?}: {e}"),
            }
        }
    }
}

/// The service's configuration for a fake PlusServer at `upstream`: one optical tool
/// `StylusToTracker` and one EM tool `EM1ToEmTracker`, clocks configured (offset 0: the fake
/// stamps with this machine's clock), method fused, output on arrival, quiet, listening on an ephemeral port.
pub fn fake_config(upstream: &str) -> tiptrack_service::ServiceConfig {
    use tiptrack_service::{SensorConfig, SensorKind};
    let sensors = vec![
        SensorConfig { clock_offset_ms: Some(0.0), ..SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical) },
        SensorConfig { clock_offset_ms: Some(0.0), ..SensorConfig::new("em1", "EM1ToEmTracker", SensorKind::Em) },
    ];
    let mut c = tiptrack_service::ServiceConfig::with_sensors(sensors);
    c.connect = vec![upstream.into()];
    c.listen = "127.0.0.1:0".into();
    c.output_mode = tiptrack_service::OutputMode::OnArrival;
    // The fusion of the two tools: an output for every valid sample once both trackers started.
    c.method = Some(tiptrack_service::Method::Fused);
    c.log = false;
    c.reconnect_initial_ms = 20;
    c.reconnect_max_ms = 100;
    c
}

/// The time now on this machine's UTC clock, ns (what the fake stamps with).
pub fn utc_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as i64
}

/// Frames in a recording.
pub fn recorded_frames(path: &std::path::Path) -> usize {
    let r = tiptrack_service::record::read_recording(path).unwrap();
    r.records.iter().filter(|r| matches!(r, tiptrack_service::record::Record::Frame { .. })).count()
}
