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
