//! A PlusServer stand-in: serves a simulated `Recording` over OpenIGTLink the way PlusServer
//! would, so the whole chain can be run and tested without hardware.
//!
//! Like PlusServer: device names as in the recording (`StylusToOpticalTracker`,
//! `EM2ToEmTracker`, …), header timestamps from the sensor's own clock (`epoch + t_sensor`), the
//! `TransformStatus`/`TransformValid` metadata only for clients that have sent a version-2
//! message, and occluded frames simply not sent (`SendValidTransformsOnly`; the simulator does
//! not produce them). Poses and positions go out as TRANSFORM; force and ultrasound tip
//! detections, which PLUS does not produce, are not sent. With `truth`, the true tip also goes
//! out as `TrueTipToReference` at the truth rate.
//!
//! Real time: each message leaves at its simulated arrival time, counted from the moment the
//! first client connected; later clients join the stream where it is. As fast as possible:
//! every client gets the whole recording at the speed of its socket, after waiting up to 200 ms
//! for its first message so that a v2 hello is honoured.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use tiptrack_igtl::{Content, Message, Timestamp, Transform};
use tiptrack_sim::{Payload, Recording};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;

use crate::clock::RefClock;
use crate::config::{wire_device_name, ServiceConfig};
use crate::error::ServiceError;
use crate::log::Log;
use crate::service::{panic_text, runtime};

pub const TRUTH_DEVICE: &str = "TrueTipToReference";

#[derive(Debug, Clone)]
pub struct StandInOptions {
    pub listen: String,
    pub realtime: bool,
    pub truth: bool,
    /// UTC ns that simulated time 0 maps to; default: when the first client connects (real
    /// time) or when the stand-in starts (as fast as possible).
    pub epoch_ns: Option<i64>,
    /// Close each client after its last message (default: keep it open, as PlusServer does).
    pub close_at_end: bool,
    pub log: bool,
    /// Play the recording again and again, lap k shifted by k × this (arrival times and
    /// timestamps alike): a stream of any length from a short simulation (`tiptrack soak`). The
    /// tools jump back to their first pose at each lap; clocks must not drift for the stamps to
    /// stay continuous.
    pub repeat_every_ns: Option<i64>,
}

impl Default for StandInOptions {
    fn default() -> Self {
        StandInOptions {
            listen: "127.0.0.1:18944".into(),
            realtime: true,
            truth: false,
            epoch_ns: None,
            close_at_end: false,
            log: true,
            repeat_every_ns: None,
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct StandInSummary {
    pub clients: u64,
    pub messages_sent: u64,
    /// Samples of the recording that have no OpenIGTLink form here (force, ultrasound tip).
    pub samples_not_sendable: u64,
    pub epoch_ns: Option<i64>,
}

pub struct StandInHandle {
    addr: SocketAddr,
    sent: Arc<AtomicU64>,
    stop: watch::Sender<bool>,
    thread: Option<JoinHandle<Result<StandInSummary, ServiceError>>>,
}

impl StandInHandle {
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    pub fn stop(&self) {
        let _ = self.stop.send(true);
    }

    /// Messages written to clients so far.
    pub fn messages_sent(&self) -> u64 {
        self.sent.load(Ordering::Relaxed)
    }

    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    pub fn join(mut self) -> Result<StandInSummary, ServiceError> {
        let t = self.thread.take().expect("joined once");
        t.join().map_err(|p| ServiceError::Thread(panic_text(&p)))?
    }
}

impl Drop for StandInHandle {
    fn drop(&mut self) {
        self.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// One message of the timeline, before its timestamp is fixed.
#[derive(Debug, Clone)]
pub(crate) struct Item {
    /// Send time, simulated reference ns.
    pub(crate) at_ns: i64,
    /// Timestamp, simulated ns on the sensor's (or reference) clock.
    pub(crate) stamp_ns: i64,
    device: String,
    what: Sent,
}

/// What one message carries: a pose (TRANSFORM), or an acoustic epoch's ranges (SENSOR, mm, NaN
/// for a beacon that did not answer).
#[derive(Debug, Clone)]
enum Sent {
    Pose([[f64; 4]; 4]),
    Ranges(Vec<f64>),
}

/// The recording's poses (and with `truth` the true tip) in send order, and how many samples
/// had no pose to send.
pub(crate) fn timeline(rec: &Recording, truth: bool) -> (Vec<Item>, u64) {
    let mut items = Vec::with_capacity(rec.samples.len());
    let mut skipped = 0;
    for s in &rec.samples {
        let matrix = match &s.payload {
            Payload::Ranges { ranges_mm } => {
                let ranges = ranges_mm.iter().map(|r| r.unwrap_or(f64::NAN)).collect();
                items.push(Item { at_ns: s.t_arrival_ns, stamp_ns: s.t_sensor_ns, device: s.device.to_string(), what: Sent::Ranges(ranges) });
                continue;
            }
            Payload::Pose { matrix, .. } => *matrix,
            Payload::Position { position_mm } => {
                let mut m = Transform::IDENTITY.matrix;
                for (i, v) in position_mm.iter().enumerate() {
                    m[i][3] = *v;
                }
                m
            }
            // The detection in the image as the translation of a TRANSFORM (z = 0: the image plane).
            Payload::UsTip { position_mm } => {
                let mut m = Transform::IDENTITY.matrix;
                m[0][3] = position_mm[0];
                m[1][3] = position_mm[1];
                m
            }
            _ => {
                skipped += 1;
                continue;
            }
        };
        items.push(Item { at_ns: s.t_arrival_ns, stamp_ns: s.t_sensor_ns, device: s.device.to_string(), what: Sent::Pose(matrix) });
    }
    if truth {
        for t in &rec.truth {
            if let Some(m) = t.tip_to_reference {
                items.push(Item { at_ns: t.t_ns, stamp_ns: t.t_ns, device: TRUTH_DEVICE.into(), what: Sent::Pose(m) });
            }
        }
        // Stable: samples keep their recorded order among equal times.
        items.sort_by_key(|i| i.at_ns);
    }
    (items, skipped)
}

/// `item` as PlusServer sends it (v2: with its status metadata), stamped `epoch_ns + stamp_ns`.
pub(crate) fn encode(item: &Item, epoch_ns: i64, v2: bool) -> Option<Vec<u8>> {
    // PlusServer truncates names to the 20-byte field and sends the full one as metadata.
    let wire = wire_device_name(&item.device);
    let content = match &item.what {
        Sent::Pose(matrix) => Content::Transform(Transform::new(*matrix)),
        Sent::Ranges(r) => Content::Sensor(tiptrack_igtl::Sensor { status: 0, unit: tiptrack_igtl::messages::sensor::UNIT_MM, data: r.clone() }),
    };
    let pose = matches!(item.what, Sent::Pose(_));
    let mut m = Message::new(wire, content).ok()?;
    m.timestamp = Timestamp::from_nanos(epoch_ns + item.stamp_ns).unwrap_or(Timestamp::UNSET);
    if v2 {
        m.version = 2;
        // As vtkPlusIgtlMessageCommon::PackTransformMessage writes them.
        if pose {
            m.metadata.push_str("TransformStatus", "OK");
            m.metadata.push_str("TransformValid", "true");
        }
        if wire.len() < item.device.len() {
            m.metadata.push_str("IGTL_DEVICE_NAME", &item.device);
        }
    }
    m.encode().ok()
}

/// The playback clock shared by the clients of a real-time stand-in.
#[derive(Clone, Copy)]
struct Playback {
    start: Instant,
    epoch_ns: i64,
}

struct Shared {
    items: Vec<Item>,
    options: StandInOptions,
    playback: Mutex<Option<Playback>>,
    clients: AtomicU64,
    sent: Arc<AtomicU64>,
    clock: RefClock,
}

impl Shared {
    fn playback(&self) -> Playback {
        *self.playback.lock().expect("playback lock").get_or_insert_with(|| Playback {
            start: Instant::now(),
            epoch_ns: self.options.epoch_ns.unwrap_or_else(|| self.clock.now_ns()),
        })
    }
}

/// Serve `recording` on `options.listen`; returns once bound.
pub fn spawn_standin(recording: &Recording, options: StandInOptions) -> Result<StandInHandle, ServiceError> {
    let rt = runtime()?;
    let listener = rt
        .block_on(TcpListener::bind(&options.listen))
        .map_err(|source| ServiceError::Bind { addr: options.listen.clone(), source })?;
    let addr = listener.local_addr().map_err(|source| ServiceError::Bind { addr: options.listen.clone(), source })?;
    let (items, skipped) = timeline(recording, options.truth);
    let clock = RefClock::start();
    let shared = Arc::new(Shared {
        items,
        playback: Mutex::new(None),
        clients: AtomicU64::new(0),
        sent: Arc::new(AtomicU64::new(0)),
        clock,
        options: options.clone(),
    });
    if !options.realtime {
        // Fixed before any client, so every client sees the same timestamps.
        shared.playback();
    }
    let (stop_tx, stop_rx) = watch::channel(false);
    let sent = shared.sent.clone();
    let thread = std::thread::Builder::new()
        .name("tiptrack-standin".into())
        .spawn(move || {
            rt.block_on(async move {
                run(listener, shared.clone(), stop_rx).await;
                let epoch_ns = shared.playback.lock().expect("playback lock").map(|p| p.epoch_ns);
                Ok(StandInSummary {
                    clients: shared.clients.load(Ordering::Relaxed),
                    messages_sent: shared.sent.load(Ordering::Relaxed),
                    samples_not_sendable: skipped,
                    epoch_ns,
                })
            })
        })
        .map_err(ServiceError::Runtime)?;
    Ok(StandInHandle { addr, sent, stop: stop_tx, thread: Some(thread) })
}

async fn run(listener: TcpListener, shared: Arc<Shared>, mut stop: watch::Receiver<bool>) {
    let log = Log { enabled: shared.options.log };
    let mut tasks = Vec::new();
    loop {
        tokio::select! {
            _ = stop.changed() => break,
            r = listener.accept() => match r {
                Ok((stream, peer)) => {
                    shared.clients.fetch_add(1, Ordering::Relaxed);
                    log.info(&format!("stand-in: client {peer} connected"));
                    let (shared, stop) = (shared.clone(), stop.clone());
                    tasks.push(tokio::spawn(async move {
                        let why = serve_one(stream, &shared, stop).await;
                        log.info(&format!("stand-in: client {peer} done: {why}"));
                    }));
                }
                Err(e) => {
                    log.warn(&format!("stand-in: accept failed: {e}"));
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
        }
    }
    for t in tasks {
        let _ = tokio::time::timeout(Duration::from_secs(1), t).await;
    }
}

fn saw_v2(buf: &[u8], seen: &mut Vec<u8>) -> bool {
    // Only the first header's version matters here; the stand-in ignores what clients send.
    seen.extend_from_slice(buf);
    seen.len() >= 2 && seen[0..2] == [0, 2]
}

async fn serve_one(mut stream: TcpStream, shared: &Shared, mut stop: watch::Receiver<bool>) -> String {
    let _ = stream.set_nodelay(true);
    let (mut rd, mut wr) = stream.split();
    let mut buf = [0u8; 4096];
    let mut first = Vec::new();
    let mut v2 = false;
    if !shared.options.realtime {
        if let Ok(Ok(n)) = tokio::time::timeout(Duration::from_millis(200), rd.read(&mut buf)).await {
            v2 = saw_v2(&buf[..n], &mut first);
        }
    }
    let pb = shared.playback();
    let repeat = shared.options.repeat_every_ns.filter(|&p| p > 0 && !shared.items.is_empty());
    // Lap of the repeated timeline, and its shift (ns).
    let mut lap = 0i64;
    let mut next = if shared.options.realtime {
        let mut elapsed = pb.start.elapsed().as_nanos() as i64;
        if let Some(p) = repeat {
            lap = elapsed / p;
            elapsed -= lap * p;
        }
        shared.items.partition_point(|i| i.at_ns < elapsed)
    } else {
        0
    };
    let mut peer_open = true;
    loop {
        if let (true, Some(_)) = (next >= shared.items.len(), repeat) {
            lap += 1;
            next = 0;
        }
        let shift = repeat.map_or(0, |p| lap * p);
        if next >= shared.items.len() {
            if shared.options.close_at_end {
                let _ = wr.shutdown().await;
                return "end of recording".into();
            }
            // Keep the connection open, as PlusServer does, until stop or the peer leaves.
            tokio::select! {
                _ = stop.changed() => return "stopped".into(),
                r = rd.read(&mut buf), if peer_open => match r {
                    Ok(0) | Err(_) => return "peer closed".into(),
                    Ok(_) => continue,
                },
            }
        }
        let item = &shared.items[next];
        let due = pb.start + Duration::from_nanos((item.at_ns + shift).max(0) as u64);
        if shared.options.realtime && Instant::now() < due {
            tokio::select! {
                _ = stop.changed() => return "stopped".into(),
                _ = tokio::time::sleep_until(due.into()) => {}
                r = rd.read(&mut buf), if peer_open => match r {
                    Ok(0) => peer_open = false,
                    Ok(n) => v2 |= saw_v2(&buf[..n], &mut first),
                    Err(_) => peer_open = false,
                },
            }
            continue;
        }
        if *stop.borrow() {
            return "stopped".into();
        }
        let Some(bytes) = encode(item, pb.epoch_ns + shift, v2) else {
            next += 1;
            continue;
        };
        if let Err(e) = wr.write_all(&bytes).await {
            return format!("write error: {e}");
        }
        shared.sent.fetch_add(1, Ordering::Relaxed);
        next += 1;
    }
}

/// Simulate built-in scenario `name` from `seed` (what the stand-in serves).
pub fn simulate_scenario(name: &str, seed: u64) -> Result<Recording, ServiceError> {
    let file = std::path::Path::new(name);
    let read = |what: &str| std::fs::read_to_string(file).map_err(|e| ServiceError::Scenario(format!("{name}: cannot read the {what}: {e}")));
    // A recording (`tiptrack simulate --out`, `tiptrack convert`) is served as it is: any device
    // names, e.g. PLUS's, played as PlusServer would send them.
    if name.ends_with(".jsonl") {
        let text = read("recording")?;
        return Recording::read_jsonl(std::io::Cursor::new(text)).map_err(|e| ServiceError::Scenario(format!("{name}: {e}")));
    }
    let sc = if name.ends_with(".toml") || file.is_file() {
        tiptrack_sim::Scenario::from_toml_str(&read("scenario")?).map_err(|e| ServiceError::Scenario(format!("{name}: {e}")))?
    } else {
        tiptrack_sim::Scenario::builtin(name).map_err(|e| ServiceError::Scenario(format!("{e} (or give the path of a scenario .toml or a recording .jsonl)")))?
    };
    Ok(tiptrack_sim::simulate(&sc, seed))
}

impl StandInSummary {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("summary serialises")
    }
}

/// The configuration a user would have for serving a simulated recording: the estimator's part
/// is tiptrack_eval::view::config_for (calibrations as measured, datasheet noise figures, clocks
/// found online; no truth), the transport's connects to `connect`.
pub fn config_for_recording(rec: &Recording, connect: &str) -> ServiceConfig {
    service_config(tiptrack_eval::view::config_for(rec), connect)
}

/// A service configuration around an estimator configuration, transport keys at their defaults.
pub fn service_config(e: tiptrack_estimator::EstimatorConfig, connect: &str) -> ServiceConfig {
    let mut c = ServiceConfig::with_sensors(e.sensors);
    c.method = Some(e.method);
    c.process_noise = e.process_noise;
    c.future_tolerance_ms = e.future_tolerance_ms;
    c.clock_reference = e.clock_reference;
    c.gate_probability = e.gate_probability;
    c.gate_reinit_after = e.gate_reinit_after;
    c.connect = vec![connect.to_string()];
    c
}

/// Yardstick: `config` with every sensor's clock configured to the simulator's true offset and
/// drift (reads the truth; tiptrack_eval::view::with_true_clocks).
pub fn with_true_clocks(mut config: ServiceConfig, rec: &Recording) -> ServiceConfig {
    config.sensors = tiptrack_eval::view::with_true_clocks(config.estimator(), rec).sensors;
    config
}
