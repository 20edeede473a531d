//! Latency and throughput of the service over loopback, for `tiptrack bench`.
//!
//! A fake PlusServer (a plain TCP listener in this process) sends TRANSFORMs for four tools
//! (optical 60 Hz, EM 40 Hz ×2, ultrasound 25 Hz), stamped with the reference clock when sent;
//! the service (fused pipeline) connects to it; a Slicer-like client reads the service's output.
//!
//! - `igtl_latency`: the streams at their real rates, service in `on-arrival` output mode (one
//!   fused TRANSFORM per sample, at its arrival time: with tick output the scheduled wait, up to a
//!   period, would dominate). Latency = the client-side time from just before the sample's
//!   `write` on the sender socket to the return of the `read` that completed the corresponding
//!   TipToReference, both on this process's monotonic clock. It is an upper bound on the time
//!   inside the service: it includes two loopback hops and the wake-ups of the sender and client
//!   threads. The k-th output answers the k-th sample (checked: counts equal, none dropped).
//! - `igtl_throughput`: the four streams interleaved, sent as fast as the service takes them
//!   (at most `IN_FLIGHT` messages ahead of what it has processed, so arrival stays within the
//!   reorder window); tick output at 60 Hz. Rate = messages / (last processed − first sent).
//!   Counted on both ends: sent by the fake server, valid at the service, refused by the pipeline.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::time::{Duration, Instant};

use tiptrack_igtl::{Content, FrameDecoder, Message, Timestamp, Transform};

use crate::clock::RefClock;
use crate::config::{OutputMode, SensorConfig, SensorKind, ServiceConfig};
use crate::error::ServiceError;
use crate::service::{spawn, ServeOptions, ServeSummary};

/// (device, sensor name, kind, rate Hz). The 25 Hz stream is a tip position sensor (an ultrasound
/// sensor would need a probe stream beside it; the load on the estimator is the same).
const STREAMS: [(&str, &str, SensorKind, f64); 4] = [
    ("StylusToTracker", "optical", SensorKind::Optical, 60.0),
    ("EM1ToEmTracker", "em1", SensorKind::Em, 40.0),
    ("EM2ToEmTracker", "em2", SensorKind::Em, 40.0),
    ("TipToImage", "tip", SensorKind::Position, 25.0),
];
const IN_FLIGHT: u64 = 512;

#[derive(Debug, Clone)]
pub struct LatencyReport {
    /// Per sample after warm-up, µs.
    pub latencies_us: Vec<f64>,
    pub sent: u64,
    pub outputs_received: u64,
    pub client_dropped: u64,
}

#[derive(Debug, Clone)]
pub struct ThroughputReport {
    /// Messages per second of each repeat.
    pub rates: Vec<f64>,
    pub sent: u64,
    /// Valid samples the service counted.
    pub received_valid: u64,
    /// Refused by the trackers or the fusion center.
    pub rejected: u64,
}

/// The bench's service: the four streams, method `method` (`None`: the default, tiptrack).
fn config(upstream: &str, mode: OutputMode, online_clocks: bool, method: Option<tiptrack_estimator::Method>) -> ServiceConfig {
    // Every tool is stamped with the reference clock when sent: offset 0 is the truth, so the
    // clocks can be configured (then what is measured is the transport and the fusion), or left
    // to the default, found online against the optical tool (the EM and US clocks' estimation
    // in the path too: its bank of offset hypotheses until enough motion collapses it).
    let sensors = STREAMS
        .iter()
        .map(|(d, n, k, _)| {
            let s = SensorConfig::new(n, d, *k);
            if online_clocks {
                s
            } else {
                SensorConfig { clock_offset_ms: Some(0.0), ..s }
            }
        })
        .collect();
    let mut c = ServiceConfig::with_sensors(sensors);
    c.method = method;
    c.connect = vec![upstream.into()];
    c.listen = "127.0.0.1:0".into();
    c.output_mode = mode;
    c.log = false;
    c
}

/// A pose on a slow circle, so the trackers see motion.
fn encode(device: &str, t_ns: i64) -> Vec<u8> {
    let s = t_ns as f64 * 1e-9;
    let mut m = Transform::IDENTITY.matrix;
    m[0][3] = 50.0 * s.sin();
    m[1][3] = 30.0 * s.cos();
    m[2][3] = 100.0;
    let mut msg = Message::new(device, Content::Transform(Transform::new(m))).expect("short device name");
    msg.timestamp = Timestamp::from_nanos(t_ns).expect("after 1970");
    msg.encode().expect("transform encodes")
}

/// The service's upstream connection, accepted on `listener`, its hello read.
fn accept_service(listener: &TcpListener) -> Result<TcpStream, ServiceError> {
    let io = |source| ServiceError::Bind { addr: "bench upstream".into(), source };
    let (mut s, _) = listener.accept().map_err(io)?;
    s.set_nodelay(true).map_err(io)?;
    let mut hello = [0u8; 256];
    s.set_read_timeout(Some(Duration::from_millis(200))).map_err(io)?;
    let _ = s.read(&mut hello);
    Ok(s)
}

fn stopped(h: crate::service::ServiceHandle) -> Result<ServeSummary, ServiceError> {
    h.stop();
    h.join()
}

/// `seconds` of the four streams at their real rates, clocks configured; the first `warmup`
/// samples are not counted.
pub fn igtl_latency(seconds: f64, warmup: usize) -> Result<LatencyReport, ServiceError> {
    igtl_latency_with(seconds, warmup, false, None)
}

/// As `igtl_latency`, with the EM and US clocks found online (`online_clocks`, the default of a
/// configuration that names no offset) or configured, through `method` (`None`: the default).
pub fn igtl_latency_with(seconds: f64, warmup: usize, online_clocks: bool, method: Option<tiptrack_estimator::Method>) -> Result<LatencyReport, ServiceError> {
    let io = |source| ServiceError::Bind { addr: "127.0.0.1:0".into(), source };
    let listener = TcpListener::bind("127.0.0.1:0").map_err(io)?;
    let up = listener.local_addr().map_err(io)?.to_string();
    let service = spawn(config(&up, OutputMode::OnArrival, online_clocks, method), ServeOptions::default())?;
    let client = TcpStream::connect(service.listen_addr()).map_err(io)?;
    client.set_nodelay(true).map_err(io)?;
    client.set_read_timeout(Some(Duration::from_millis(100))).map_err(io)?;
    let mut sender = accept_service(&listener)?;
    std::thread::sleep(Duration::from_millis(100)); // the client is registered by now

    let due = schedule(seconds);
    let total = due.len();
    let reader = std::thread::spawn(move || read_frames(client, total, seconds, b"TipToReference"));
    let sent_at = send_on_schedule(&mut sender, &due)?;
    let got = reader.join().map_err(|p| ServiceError::Thread(crate::service::panic_text(&p)))?;
    let summary = stopped(service)?;
    let latencies_us = sent_at
        .iter()
        .zip(&got)
        .skip(warmup)
        .map(|(s, r)| r.saturating_duration_since(*s).as_secs_f64() * 1e6)
        .collect();
    let dropped = summary.clients.connected.iter().chain(&summary.clients.finished).map(|c| c.dropped).sum();
    Ok(LatencyReport { latencies_us, sent: total as u64, outputs_received: got.len() as u64, client_dropped: dropped })
}

/// The schedule: every stream at its rate from a phase of its own, merged in time order.
fn schedule(seconds: f64) -> Vec<(Duration, usize)> {
    let n_of = |hz: f64| (seconds * hz) as usize;
    let mut due: Vec<(Duration, usize)> = STREAMS
        .iter()
        .enumerate()
        .flat_map(|(k, s)| (0..n_of(s.3)).map(move |i| (Duration::from_secs_f64((i as f64 + 0.1 * k as f64 + 0.05) / s.3), k)))
        .collect();
    due.sort();
    due
}

/// Each sample of `due` written at its time, stamped with the reference clock; when each write began.
fn send_on_schedule(sender: &mut TcpStream, due: &[(Duration, usize)]) -> Result<Vec<Instant>, ServiceError> {
    let io = |source| ServiceError::Bind { addr: "bench upstream".into(), source };
    let clock = RefClock::start();
    let start = Instant::now();
    let mut sent_at = Vec::with_capacity(due.len());
    for (at, k) in due {
        let when = start + *at;
        let now = Instant::now();
        if when > now {
            std::thread::sleep(when - now);
        }
        let bytes = encode(STREAMS[*k].0, clock.now_ns());
        sent_at.push(Instant::now());
        sender.write_all(&bytes).map_err(io)?;
    }
    Ok(sent_at)
}

/// When each frame named `device` (any device if empty) was completed by a read, up to `total`.
fn read_frames(mut client: TcpStream, total: usize, seconds: f64, device: &'static [u8]) -> Vec<Instant> {
    let mut dec = FrameDecoder::default();
    let mut buf = [0u8; 16384];
    let mut got = Vec::with_capacity(total);
    let end = Instant::now() + Duration::from_secs_f64(seconds + 2.0);
    while got.len() < total && Instant::now() < end {
        match client.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                let at = Instant::now();
                dec.push(&buf[..n]);
                while let Ok(Some(f)) = dec.next_frame() {
                    if device.is_empty() || f.header.device_name.as_bytes() == device {
                        got.push(at);
                    }
                }
            }
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(_) => break,
        }
    }
    got
}

/// The floor under `igtl_latency`: the same streams, schedule, threads and loopback sockets, with a
/// relay in place of the service (a current-thread tokio task, as the service's, that writes each
/// read on to the client as it is). What `igtl_latency` measures above this is the service's own
/// work; this part is the machine's (thread wake-ups and two loopback hops), and moves with its load.
pub fn relay_floor(seconds: f64, warmup: usize) -> Result<LatencyReport, ServiceError> {
    let io = |source| ServiceError::Bind { addr: "127.0.0.1:0".into(), source };
    let up = TcpListener::bind("127.0.0.1:0").map_err(io)?;
    let up_addr = up.local_addr().map_err(io)?;
    let down = TcpListener::bind("127.0.0.1:0").map_err(io)?;
    let down_addr = down.local_addr().map_err(io)?;
    down.set_nonblocking(true).map_err(io)?;
    let relay = std::thread::spawn(move || -> std::io::Result<()> {
        use tokio::io::{AsyncReadExt, AsyncWriteExt};
        let rt = crate::service::runtime().map_err(|e| std::io::Error::other(e.to_string()))?;
        rt.block_on(async move {
            let mut from = tokio::net::TcpStream::connect(up_addr).await?;
            from.set_nodelay(true)?;
            let (mut to, _) = tokio::net::TcpListener::from_std(down)?.accept().await?;
            to.set_nodelay(true)?;
            let mut buf = vec![0u8; 16384];
            loop {
                let n = from.read(&mut buf).await?;
                if n == 0 {
                    return Ok(());
                }
                to.write_all(&buf[..n]).await?;
            }
        })
    });
    let (mut sender, _) = up.accept().map_err(io)?;
    sender.set_nodelay(true).map_err(io)?;
    let client = TcpStream::connect(down_addr).map_err(io)?;
    client.set_nodelay(true).map_err(io)?;
    client.set_read_timeout(Some(Duration::from_millis(100))).map_err(io)?;
    std::thread::sleep(Duration::from_millis(100));
    let due = schedule(seconds);
    let total = due.len();
    let reader = std::thread::spawn(move || read_frames(client, total, seconds, b""));
    let sent_at = send_on_schedule(&mut sender, &due)?;
    let got = reader.join().map_err(|p| ServiceError::Thread(crate::service::panic_text(&p)))?;
    drop(sender);
    let _ = relay.join();
    let latencies_us = sent_at.iter().zip(&got).skip(warmup).map(|(s, r)| r.saturating_duration_since(*s).as_secs_f64() * 1e6).collect();
    Ok(LatencyReport { latencies_us, sent: total as u64, outputs_received: got.len() as u64, client_dropped: 0 })
}

/// `repeats` bursts of `messages` each, the four streams interleaved, the default method.
pub fn igtl_throughput(messages: u64, repeats: usize) -> Result<ThroughputReport, ServiceError> {
    igtl_throughput_with(messages, repeats, None)
}

/// As `igtl_throughput`, through `method` (`None`: the default).
pub fn igtl_throughput_with(messages: u64, repeats: usize, method: Option<tiptrack_estimator::Method>) -> Result<ThroughputReport, ServiceError> {
    let io = |source| ServiceError::Bind { addr: "127.0.0.1:0".into(), source };
    let listener = TcpListener::bind("127.0.0.1:0").map_err(io)?;
    let up = listener.local_addr().map_err(io)?.to_string();
    let service = spawn(config(&up, OutputMode::Tick, false, method), ServeOptions::default())?;
    let mut sender = accept_service(&listener)?;
    let clock = RefClock::start();
    let mut last = [i64::MIN; 4];
    let mut rates = Vec::new();
    let mut sent = 0u64;
    let mut batch = Vec::new();
    for _ in 0..repeats {
        let base = service.frames_processed();
        let start = Instant::now();
        let mut i = 0u64;
        while i < messages {
            // Keep at most IN_FLIGHT messages ahead of the engine.
            while sent - service.frames_processed() >= IN_FLIGHT {
                std::thread::yield_now();
            }
            batch.clear();
            for _ in 0..64.min(messages - i) {
                let k = (i % 4) as usize;
                // Strictly increasing per tool, as a tracker's clock is.
                let t = clock.now_ns().max(last[k] + 1);
                last[k] = t;
                batch.extend_from_slice(&encode(STREAMS[k].0, t));
                i += 1;
                sent += 1;
            }
            sender.write_all(&batch).map_err(io)?;
        }
        while service.frames_processed() < base + messages {
            std::hint::spin_loop();
        }
        rates.push(messages as f64 / start.elapsed().as_secs_f64());
    }
    let summary = stopped(service)?;
    let received_valid = summary.sensors.iter().map(|s| s.counters.valid).sum();
    let rejected = summary.sensors.iter().filter_map(|s| s.estimator.as_ref()).map(|e| e.rejected + e.duplicates).sum();
    Ok(ThroughputReport { rates, sent, received_valid, rejected })
}
