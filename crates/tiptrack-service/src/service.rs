//! The live service: upstream clients, the engine loop, the output schedule, recording and the
//! listening server, on one single-threaded tokio runtime in a thread of its own, so that callers
//! (Rust tests, the Python face) get a plain blocking handle.
//!
//! Determinism: the engine sees connection events, frames and ticks in one sequence, and that
//! sequence is what the recording stores. Output ticks are on a fixed grid of the reference
//! clock (multiples of the period), and the tick time written is the scheduled one, not the
//! moment the timer fired. Before each tick the engine drains every event already queued, so a
//! tick sees all messages that had arrived by then. In `on-arrival` output mode there is one
//! output per valid sample instead, at its arrival time, recorded as a tick right after its frame.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::net::TcpListener;
use tokio::sync::{mpsc, watch};

use crate::client::{upstream_loop, UpEvent};
use crate::clock::RefClock;
use crate::config::{OutputMode, ServiceConfig};
use crate::engine::{ConnectionCounters, Engine, SensorReport};
use crate::error::ServiceError;
use crate::log::Log;
use crate::output::{fused_messages, service_status, status_messages, OutputDigest, Outgoing, Versions};
use crate::pipeline::{FusedTip, Pipeline};
use crate::record::{Record, RecordWriter};
use crate::server::{accept_loop, Clients, ClientsSummary};

#[derive(Default)]
pub struct ServeOptions {
    /// Keep every fused output in the summary (tests, `--duration` runs from Python).
    pub keep_outputs: bool,
    /// Stop by itself after this long.
    pub duration: Option<Duration>,
    /// Replace the default pipeline (the fused one); see [`crate::pipeline::by_name`].
    pub pipeline: Option<Box<dyn Pipeline>>,
    /// Devices whose messages from upstream go to the clients unchanged, beside the outputs
    /// (`serve --scenario S --truth`: the stand-in's `TrueTipToReference`).
    pub forward: Vec<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordSummary {
    pub path: String,
    pub records: u64,
    pub bytes: u64,
    /// Recording stopped early because of this I/O error; serving went on.
    pub error: Option<String>,
}

#[derive(Debug, Clone, Serialize)]
pub struct ServeSummary {
    pub pipeline: String,
    pub listen: String,
    pub started_ns: i64,
    pub stopped_ns: i64,
    /// Output requests (tick records): timer ticks, or valid samples in `on-arrival` mode.
    pub ticks: u64,
    /// Ticks skipped because the loop fell more than one period behind.
    pub ticks_skipped: u64,
    pub outputs_sent: u64,
    /// OutputDigest of every output (replay of the recording gives the same if bit-exact).
    pub outputs_digest: String,
    pub frames: u64,
    #[serde(skip)]
    pub outputs: Vec<FusedTip>,
    pub sensors: Vec<SensorReport>,
    pub connections: BTreeMap<u32, ConnectionCounters>,
    pub clients: ClientsSummary,
    pub record: Option<RecordSummary>,
}

impl ServeSummary {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("summary serialises")
    }
}

/// A running service.
pub struct ServiceHandle {
    listen_addr: SocketAddr,
    clock: RefClock,
    frames: Arc<AtomicU64>,
    stop: watch::Sender<bool>,
    thread: Option<JoinHandle<Result<ServeSummary, ServiceError>>>,
}

impl ServiceHandle {
    /// Where clients connect (the actual port when 0 was configured).
    pub fn listen_addr(&self) -> SocketAddr {
        self.listen_addr
    }

    pub fn stop(&self) {
        let _ = self.stop.send(true);
    }

    /// The reference clock the service stamps arrivals and outputs with (latency measurements).
    pub fn clock(&self) -> RefClock {
        self.clock
    }

    /// Frames the engine has processed so far (for throughput measurements).
    pub fn frames_processed(&self) -> u64 {
        self.frames.load(Ordering::Relaxed)
    }

    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Wait for the end (after `stop`, a configured duration, or a fatal error).
    pub fn join(mut self) -> Result<ServeSummary, ServiceError> {
        let t = self.thread.take().expect("joined once");
        t.join().map_err(|p| ServiceError::Thread(panic_text(&p)))?
    }
}

impl Drop for ServiceHandle {
    fn drop(&mut self) {
        self.stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

pub(crate) fn panic_text(p: &Box<dyn std::any::Any + Send>) -> String {
    p.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| p.downcast_ref::<String>().cloned()).unwrap_or_default()
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime, ServiceError> {
    tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(ServiceError::Runtime)
}

/// Bind, start, return at once. Bind errors and configuration errors are returned here.
pub fn spawn(config: ServiceConfig, options: ServeOptions) -> Result<ServiceHandle, ServiceError> {
    config.validate()?;
    // A server that cannot be resolved is a typo, not a PlusServer that is starting: refused now
    // rather than retried for ever.
    for addr in &config.connect {
        use std::net::ToSocketAddrs;
        if let Err(source) = addr.to_socket_addrs() {
            return Err(ServiceError::Resolve { addr: addr.clone(), source });
        }
    }
    let rt = runtime()?;
    let listener = rt
        .block_on(TcpListener::bind(&config.listen))
        .map_err(|source| ServiceError::Bind { addr: config.listen.clone(), source })?;
    let listen_addr =
        listener.local_addr().map_err(|source| ServiceError::Bind { addr: config.listen.clone(), source })?;
    let pipeline: Box<dyn Pipeline> = match options.pipeline {
        Some(p) => p,
        None => crate::pipeline::configured(&config)?,
    };
    let writer = match &config.record {
        Some(p) => Some(RecordWriter::create(Path::new(p), Duration::from_millis(config.record_flush_ms.max(1)))?),
        None => None,
    };
    let (stop_tx, stop_rx) = watch::channel(false);
    let frames = Arc::new(AtomicU64::new(0));
    let clock = RefClock::start();
    let run = Run {
        clock,
        config,
        listen_addr,
        pipeline,
        writer,
        keep: options.keep_outputs,
        duration: options.duration,
        frames: frames.clone(),
        forward: options.forward,
    };
    let thread = std::thread::Builder::new()
        .name("tiptrack-serve".into())
        .spawn(move || rt.block_on(run.run(listener, stop_rx)))
        .map_err(ServiceError::Runtime)?;
    Ok(ServiceHandle { listen_addr, clock, frames, stop: stop_tx, thread: Some(thread) })
}

struct Run {
    clock: RefClock,
    config: ServiceConfig,
    listen_addr: SocketAddr,
    pipeline: Box<dyn Pipeline>,
    writer: Option<RecordWriter>,
    keep: bool,
    duration: Option<Duration>,
    frames: Arc<AtomicU64>,
    forward: Vec<String>,
}

/// Engine + recorder: every input goes through `feed`, so live and replay see the same calls
/// and the recording holds exactly that sequence.
struct Core {
    engine: Engine,
    writer: Option<RecordWriter>,
    record_error: Option<String>,
    /// Records and bytes appended before the recording stopped.
    record_written: (u64, u64),
    frames: u64,
    frames_shared: Arc<AtomicU64>,
    log: Log,
    /// Output requests so far, outputs sent, outputs kept.
    ticks: u64,
    sent: u64,
    keep: bool,
    outputs: Vec<FusedTip>,
    digest: OutputDigest,
    /// Devices passed to the clients unchanged (ServeOptions::forward).
    forward: Vec<String>,
    /// Disagreement alarms already logged: (pair of sensors, alarm count).
    alarms_logged: std::collections::BTreeSet<(String, String, u64)>,
}

/// An upstream frame of a forwarded device, as the clients get it (the sender's own bytes).
fn forwarded(ev: &UpEvent, forward: &[String]) -> Option<Outgoing> {
    let UpEvent::Frame { raw, .. } = ev else { return None };
    if forward.is_empty() || raw.len() < tiptrack_igtl::header::HEADER_SIZE {
        return None;
    }
    // DEVICE_NAME: bytes 14..34 of the header, NUL-padded.
    let name = &raw[14..34];
    let name = &name[..name.iter().position(|&b| b == 0).unwrap_or(name.len())];
    forward.iter().any(|f| f.as_bytes() == name).then(|| Outgoing::same(raw.clone()))
}

impl Core {
    /// A disagreement alarm newly raised is said once on the console (it is in the status too).
    fn log_alarms(&mut self, reports: &[SensorReport]) {
        for r in reports {
            let Some(d) = r.estimator.as_ref().and_then(|e| e.disagreement.as_ref()) else { continue };
            let pair = if r.sensor < d.with { (r.sensor.clone(), d.with.clone()) } else { (d.with.clone(), r.sensor.clone()) };
            if d.alarms > 0 && self.alarms_logged.insert((pair.0, pair.1, d.alarms)) {
                self.log.warn(&format!(
                    "{} and {} disagree by {:.1} mm (χ² {:.0} > {:.1}): a wrong registration, calibration or tool? \
                     the fused covariance carries it while it lasts",
                    r.sensor, d.with, d.offset_norm_mm, d.chi2, d.threshold
                ));
            }
        }
    }

    /// A write failed (disk full, …): stop recording, keep serving. What was handed to the OS
    /// before stays readable (the file ends in a torn tail at worst).
    fn stop_recording(&mut self, e: ServiceError) {
        self.log.warn(&format!("recording stopped: {e}; serving goes on"));
        self.record_error = Some(e.to_string());
        if let Some(w) = self.writer.take() {
            self.record_written = (w.records, w.bytes);
        }
    }

    fn record(&mut self, r: Record) {
        if let Some(w) = &mut self.writer {
            let res = w.append(&r).and_then(|_| w.maybe_flush(Instant::now()));
            if let Err(e) = res {
                self.stop_recording(e);
            }
        }
    }

    /// Returns the arrival time of a frame that gave the pipeline a valid pose.
    fn feed(&mut self, ev: UpEvent) -> Option<i64> {
        let mut measured = None;
        match ev {
            UpEvent::Connected { conn, t_ns, peer } => {
                self.engine.on_connect(conn, t_ns, &peer);
                self.record(Record::Connect { conn, t_ns, peer });
            }
            UpEvent::Frame { conn, arrival_ns, raw } => {
                self.frames += 1;
                self.frames_shared.store(self.frames, Ordering::Relaxed);
                if self.engine.on_frame(conn, arrival_ns, &raw) > 0 {
                    measured = Some(arrival_ns);
                }
                for name in self.engine.take_new_unknown().into_iter().filter(|n| !self.forward.contains(n)) {
                    self.log.warn(&format!(
                        "device {name:?} is not configured: its samples are ignored (configured: {}); \
                         rename a sensor's device to it in tiptrack.toml if it is one of them",
                        self.engine.configured_devices().join(", ")
                    ));
                }
                self.record(Record::Frame { conn, arrival_ns, raw });
            }
            UpEvent::Closed { conn, t_ns, reason } => {
                self.engine.on_disconnect(conn, t_ns, &reason);
                self.record(Record::Disconnect { conn, t_ns, reason });
            }
        }
        measured
    }

    /// The output at `t_ns` (recorded as a tick, so replay asks for it too), appended to `out`.
    fn output(&mut self, t_ns: i64, device: &str, names: &[String], want: Versions, out: &mut Vec<Outgoing>) -> Result<(), ServiceError> {
        self.record(Record::Tick { t_ns });
        self.ticks += 1;
        if let Some(tip) = self.engine.on_tick(t_ns) {
            out.extend(fused_messages(device, &tip, names, want)?);
            self.sent += 1;
            self.digest.add(&tip);
            if self.keep {
                self.outputs.push(tip);
            }
        }
        Ok(())
    }

    fn flush_due(&mut self) {
        if let Some(w) = &mut self.writer {
            if let Err(e) = w.maybe_flush(Instant::now()) {
                self.stop_recording(e);
            }
        }
    }
}

#[derive(Serialize)]
struct SessionJson<'a> {
    format: &'static str,
    pipeline: &'a str,
    started_ns: i64,
    config: &'a ServiceConfig,
}

pub(crate) fn session_json(config: &ServiceConfig, pipeline: &str, started_ns: i64) -> String {
    serde_json::to_string(&SessionJson { format: "tiptrack-service-recording", pipeline, started_ns, config })
        .expect("session serialises")
}

#[derive(Serialize)]
struct ServiceStatusJson<'a> {
    t_ns: i64,
    pipeline: &'a str,
    clients: usize,
    client_drops: u64,
    rejected_peers: u64,
    connections: &'a BTreeMap<u32, ConnectionCounters>,
    /// `recording` (none configured: absent): "on", or why it stopped (the disk filled up, …);
    /// the service fuses on either way.
    #[serde(skip_serializing_if = "Option::is_none")]
    recording: Option<String>,
    /// The motion's q in force (mm²/s³): how hard the estimator now expects the hand to
    /// accelerate (found online by default; docs/serve.md "The motion's q, found online").
    #[serde(skip_serializing_if = "Option::is_none")]
    motion_q_mm2_s3: Option<f64>,
}

impl Run {
    async fn run(self, listener: TcpListener, mut stop: watch::Receiver<bool>) -> Result<ServeSummary, ServiceError> {
        let Run { clock, config, listen_addr, pipeline, writer, keep, duration, frames, forward } = self;
        let log = Log { enabled: config.log };
        let started_ns = clock.now_ns();
        let config = Arc::new(config);
        let mut core = Core {
            engine: Engine::new((*config).clone(), pipeline),
            writer,
            record_error: None,
            record_written: (0, 0),
            frames: 0,
            frames_shared: frames,
            log,
            ticks: 0,
            sent: 0,
            keep,
            outputs: Vec::new(),
            digest: OutputDigest::default(),
            forward,
            alarms_logged: Default::default(),
        };
        let session = session_json(&config, core.engine.pipeline_name(), started_ns);
        core.record(Record::Session { json: session });
        if let Some(w) = &mut core.writer {
            // The session record first, on disk before anything else can be lost.
            let _ = w.flush();
        }
        log.info(&format!("listening on {listen_addr} (Slicer connects here); pipeline {}; Ctrl-C stops", core.engine.pipeline_name()));

        let clients = Clients::new();
        let acceptor = tokio::spawn(accept_loop(listener, clients.clone(), config.clone(), log));
        let (tx, mut rx) = mpsc::channel::<UpEvent>(4096);
        let ids = Arc::new(AtomicU32::new(1));
        // The upstream tasks have their own stop signal: the loop may also end by its duration.
        let (up_stop, up_stop_rx) = watch::channel(false);
        let mut upstream = Vec::new();
        for addr in &config.connect {
            upstream.push(tokio::spawn(upstream_loop(
                addr.clone(),
                ids.clone(),
                tx.clone(),
                clock,
                config.clone(),
                up_stop_rx.clone(),
                log,
            )));
        }
        drop(tx);

        let period = config.period_ns();
        let status_every = config.status_every();
        let names: Vec<String> = config.sensors.iter().map(|s| s.name.clone()).collect();
        let mut next_tick = started_ns.div_euclid(period) * period + period;
        let deadline = duration.map(|d| Instant::now() + d);
        let on_arrival = config.output_mode == OutputMode::OnArrival;
        let (mut timer_ticks, mut skipped) = (0u64, 0u64);
        let mut fatal = None;
        let mut rx_open = true;
        loop {
            let tick_at = clock.instant_of(next_tick);
            let flush_at = core.writer.as_ref().and_then(|w| w.flush_deadline());
            let end_at = deadline;
            tokio::select! {
                biased;
                _ = stop.changed() => break,
                _ = async { tokio::time::sleep_until(end_at.expect("guarded").into()).await }, if end_at.is_some() => break,
                ev = rx.recv(), if rx_open => match ev {
                    Some(ev) => {
                        if let Some(m) = forwarded(&ev, &core.forward) {
                            clients.broadcast(&[m]);
                        }
                        let mut sent = false;
                        if let (Some(t), true) = (core.feed(ev), on_arrival) {
                            let mut out = Vec::new();
                            if let Err(e) = core.output(t, &config.output_device, &names, clients.versions(), &mut out) {
                                fatal = Some(e);
                                break;
                            }
                            clients.broadcast(&out);
                            sent = !out.is_empty();
                        }
                        if sent {
                            // Let the clients' writers put the output on the wire first (this
                            // thread runs them): the clock learning below is no one's wait.
                            // Nothing reaches the estimator in between, so the order of its
                            // work, and replay's equality, are unchanged.
                            tokio::task::yield_now().await;
                        }
                        // The clocks learn from the sample once its output is out.
                        core.engine.idle();
                    }
                    // Every upstream task has ended (none configured): keep ticking.
                    None => rx_open = false,
                },
                _ = tokio::time::sleep_until(tick_at.into()) => {
                    let t = next_tick;
                    timer_ticks += 1;
                    let mut out = Vec::new();
                    // On arrival, the outputs went out with their frames; the timer only paces status.
                    if !on_arrival {
                        while let Ok(ev) = rx.try_recv() {
                            if let Some(m) = forwarded(&ev, &core.forward) {
                                out.push(m);
                            }
                            core.feed(ev);
                        }
                        if let Err(e) = core.output(t, &config.output_device, &names, clients.versions(), &mut out) {
                            fatal = Some(e);
                            break;
                        }
                    }
                    if timer_ticks % status_every == 1 || status_every == 1 {
                        core.engine.idle();
                        let reports = core.engine.sensor_reports(t);
                        core.log_alarms(&reports);
                        if let Ok(m) = status_messages(&reports, clients.versions()) {
                            out.extend(m);
                        }
                        let cs = clients.summary();
                        let json = serde_json::to_string(&ServiceStatusJson {
                            t_ns: t,
                            pipeline: core.engine.pipeline_name(),
                            clients: cs.connected.len(),
                            client_drops: cs.connected.iter().chain(&cs.finished).map(|c| c.dropped).sum(),
                            rejected_peers: cs.rejected_not_allowed + cs.rejected_full,
                            connections: core.engine.connections(),
                            recording: config.record.as_ref().map(|_| match &core.record_error {
                                None => "on".to_string(),
                                Some(e) => format!("stopped: {e}"),
                            }),
                            motion_q_mm2_s3: core.engine.motion_q_mm2_s3(),
                        }).expect("status serialises");
                        if let Ok(m) = service_status(t, &json, clients.versions()) {
                            out.push(m);
                        }
                    }
                    clients.broadcast(&out);
                    next_tick += period;
                    // Fell behind (machine stalled): skip to the next future grid point.
                    let now = clock.now_ns();
                    if next_tick + period < now {
                        let behind = (now - next_tick) / period;
                        skipped += behind as u64;
                        next_tick += behind * period;
                    }
                }
                _ = async { tokio::time::sleep_until(flush_at.expect("guarded").into()).await }, if flush_at.is_some() => core.flush_due(),
            }
        }

        // Orderly end: upstream tasks report their close, then the end marker, then flush.
        let _ = up_stop.send(true);
        for u in upstream {
            let _ = tokio::time::timeout(Duration::from_secs(2), u).await;
        }
        while let Ok(ev) = rx.try_recv() {
            core.feed(ev);
        }
        let stopped_ns = clock.now_ns();
        core.engine.idle();
        core.record(Record::End { t_ns: stopped_ns });
        if let Some(w) = &mut core.writer {
            let _ = w.flush();
        }
        clients.close_all("shutdown");
        // Give client tasks a moment to send what is queued and close.
        for _ in 0..20 {
            if clients.is_empty() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        acceptor.abort();
        if let Some(e) = fatal {
            return Err(e);
        }
        let record = config.record.as_ref().map(|p| RecordSummary {
            path: p.clone(),
            records: core.writer.as_ref().map_or(core.record_written.0, |w| w.records),
            bytes: core.writer.as_ref().map_or(core.record_written.1, |w| w.bytes),
            error: core.record_error.clone(),
        });
        Ok(ServeSummary {
            pipeline: core.engine.pipeline_name().to_string(),
            listen: listen_addr.to_string(),
            started_ns,
            stopped_ns,
            ticks: core.ticks,
            ticks_skipped: skipped,
            outputs_sent: core.sent,
            outputs_digest: core.digest.hex(),
            frames: core.frames,
            outputs: std::mem::take(&mut core.outputs),
            sensors: core.engine.sensor_reports(stopped_ns),
            connections: core.engine.connections().clone(),
            clients: clients.summary(),
            record,
        })
    }
}
