//! `tiptrack soak`: the whole chain for a long time, measured.
//!
//! The simulator plays PlusServer (the stand-in, looping a simulated segment of the nominal
//! session: an optical tool and three EM coils, each at `rate_hz` or at their real rates), the
//! service fuses it in `on-arrival` mode and records it, `clients` Slicer-like clients read it.
//! Every `row_s` seconds a row: the process's RSS, the in→out latency percentiles of that row,
//! messages in and out. At the end: messages sent / recorded / refused / lost, the recording's
//! size, and the bit-exact replay check (the recording replayed streaming; its output digest
//! against the live one).
//!
//! In→out latency: from the return of the service's `read` that completed a sample (its arrival
//! time, which is the fused output's timestamp in on-arrival mode) to the return of the client's
//! `read` that completed that output, both on the service's reference clock (same process). It
//! includes framing, the estimator, encoding, the client queue, one loopback hop and the
//! client thread's wake-up.
//!
//! RSS is the whole process's (stand-in and clients included: both are bounded, the stand-in's
//! segment is simulated once before the run).

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tiptrack_igtl::FrameDecoder;
use tiptrack_sim::Scenario;

use crate::clock::RefClock;
use crate::config::OutputMode;
use crate::error::ServiceError;
use crate::pipeline::by_name;
use crate::replay::replay_each;
use crate::service::{panic_text, spawn, ServeOptions, ServeSummary};
use crate::standin::{config_for_recording, spawn_standin, StandInOptions};

#[derive(Debug, Clone)]
pub struct SoakOptions {
    pub minutes: f64,
    /// Every tool's rate, Hz; `None`: their real rates (optical 60 Hz, EM 40 Hz).
    pub rate_hz: Option<f64>,
    pub clients: usize,
    /// Where the service records (streamed back for the replay check at the end).
    pub record: PathBuf,
    pub seed: u64,
    /// Length of the simulated segment the stand-in loops.
    pub segment_s: f64,
    /// Length of one row (a minute; shorter for a smoke run).
    pub row_s: f64,
    /// RSS is sampled this often.
    pub rss_every_s: f64,
    /// RSS growth is counted from the end of this warm-up.
    pub warmup_s: f64,
}

impl Default for SoakOptions {
    fn default() -> Self {
        SoakOptions {
            minutes: 60.0,
            rate_hz: Some(1000.0),
            clients: 2,
            record: std::env::temp_dir().join("tiptrack-soak.ttrec"),
            seed: 1,
            segment_s: 60.0,
            row_s: 60.0,
            rss_every_s: 10.0,
            warmup_s: 300.0,
        }
    }
}

/// One row (a minute).
#[derive(Debug, Clone, Default, Serialize)]
pub struct SoakRow {
    pub row: u32,
    pub t_s: f64,
    pub rss_mb: f64,
    /// Messages the stand-in sent / the service processed, in this row.
    pub sent: u64,
    pub frames_in: u64,
    /// Fused TipToReference messages the clients received in this row (all clients).
    pub outputs_received: u64,
    pub latency_p50_us: f64,
    pub latency_p99_us: f64,
    pub latency_p999_us: f64,
    pub latency_max_us: f64,
    /// The machine's 1-minute load average at the row's end (2 cores shared: what competed).
    pub load_avg_1m: f64,
    /// CPU seconds this process used in the row (service, stand-in and clients).
    pub cpu_s: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct SoakReport {
    pub minutes: f64,
    pub rate_hz: Option<f64>,
    pub tools: Vec<String>,
    pub clients: usize,
    pub rows: Vec<SoakRow>,
    /// (seconds since start, RSS MB).
    pub rss: Vec<(f64, f64)>,
    pub rss_warm_mb: f64,
    pub rss_end_mb: f64,
    pub rss_max_after_warmup_mb: f64,
    /// RSS at the end minus RSS at the end of the warm-up.
    pub rss_growth_mb: f64,
    /// Messages the stand-in wrote / the service processed / the recording holds.
    pub sent: u64,
    pub frames_in: u64,
    pub frames_recorded: u64,
    /// Processed by the service (its input) but not in the recording: the goal is 0.
    pub lost: u64,
    /// Sent by the stand-in but not read by the service when it stopped (still in the socket).
    pub in_flight_at_stop: u64,
    /// Refused by the transport (malformed, bad CRC, unknown device, not OK) and by the
    /// estimator (gated, duplicates, from the future, …).
    pub refused: u64,
    pub refused_transport: u64,
    pub refused_estimator: u64,
    pub outputs_sent: u64,
    pub outputs_received: Vec<u64>,
    /// Messages dropped from the clients' full queues.
    pub client_dropped: u64,
    pub recording_bytes: u64,
    pub replay_outputs: u64,
    pub replay_bit_exact: bool,
    pub replay_s: f64,
    /// The worst row's p99, µs.
    pub p99_latency_us_max: f64,
}

/// Latency histogram: 1 µs bins to 10 ms, 100 µs bins to 1 s, then one overflow bin; fixed size,
/// so a long run does not grow it.
#[derive(Clone)]
struct Hist {
    bins: Vec<u64>,
    n: u64,
    max_us: f64,
}

const FINE: usize = 10_000;
const COARSE: usize = 9_900;

impl Hist {
    fn new() -> Self {
        Hist { bins: vec![0; FINE + COARSE + 1], n: 0, max_us: 0.0 }
    }

    fn add(&mut self, us: f64) {
        let us = us.max(0.0);
        let i = if us < FINE as f64 { us as usize } else { (FINE + ((us - FINE as f64) / 100.0) as usize).min(FINE + COARSE) };
        self.bins[i] += 1;
        self.n += 1;
        self.max_us = self.max_us.max(us);
    }

    fn merge(&mut self, o: &Hist) {
        self.bins.iter_mut().zip(&o.bins).for_each(|(a, b)| *a += b);
        self.n += o.n;
        self.max_us = self.max_us.max(o.max_us);
    }

    fn clear(&mut self) {
        self.bins.iter_mut().for_each(|b| *b = 0);
        self.n = 0;
        self.max_us = 0.0;
    }

    /// Upper edge of the bin holding quantile `q`.
    fn quantile(&self, q: f64) -> f64 {
        if self.n == 0 {
            return f64::NAN;
        }
        let want = ((self.n as f64) * q).ceil().max(1.0) as u64;
        let mut seen = 0;
        for (i, &b) in self.bins.iter().enumerate() {
            seen += b;
            if seen >= want {
                let edge = if i < FINE { (i + 1) as f64 } else { FINE as f64 + 100.0 * (i - FINE + 1) as f64 };
                return edge.min(self.max_us);
            }
        }
        self.max_us
    }
}

/// The soak's simulated segment: the nominal session's optical tool and EM coils (no force
/// sensor: PLUS has no message for it), clocks without drift so that the loop's stamps stay
/// continuous.
pub fn soak_scenario(rate_hz: Option<f64>, segment_s: f64) -> Result<Scenario, ServiceError> {
    let bad = |e: tiptrack_sim::SimError| ServiceError::Scenario(e.to_string());
    let mut sc = Scenario::builtin("nominal").map_err(bad)?;
    sc.name = "soak".into();
    sc.duration_s = segment_s;
    sc.sensors.force.enabled = false;
    sc.sensors.optical.clock.drift_ppm = 0.0;
    sc.sensors.em.clock.drift_ppm = 0.0;
    if let Some(r) = rate_hz {
        sc.sensors.optical.rate_hz = r;
        sc.sensors.em.rate_hz = r;
    }
    sc.validate().map_err(bad)?;
    Ok(sc)
}

/// This process's resident set, MB (Linux; `None` elsewhere).
pub fn rss_mb() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmRSS:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// The 1-minute load average (Linux; NaN elsewhere).
fn load_avg() -> f64 {
    std::fs::read_to_string("/proc/loadavg").ok().and_then(|s| s.split_whitespace().next()?.parse().ok()).unwrap_or(f64::NAN)
}

/// CPU time (user + system) of this process so far, s (Linux; NaN elsewhere).
fn cpu_s() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else { return f64::NAN };
    // Fields after the command name (which may hold spaces) ; utime and stime are the 14th and 15th.
    let Some(rest) = s.rsplit_once(')').map(|x| x.1) else { return f64::NAN };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN);
    // Clock ticks are 100 Hz on Linux (USER_HZ).
    (ticks(11) + ticks(12)) / 100.0
}

struct ClientShared {
    hist: Mutex<Hist>,
    received: AtomicU64,
}

/// A Slicer-like client: sends the v2 hello, reads everything, times each TipToReference.
fn client(addr: std::net::SocketAddr, clock: RefClock, device: String, shared: Arc<ClientShared>, stop: Arc<AtomicBool>) -> Result<(), std::io::Error> {
    let mut s = TcpStream::connect(addr)?;
    s.set_nodelay(true)?;
    s.set_read_timeout(Some(Duration::from_millis(100)))?;
    s.write_all(&crate::client::hello())?;
    let mut dec = FrameDecoder::default();
    let mut buf = vec![0u8; 64 * 1024];
    while !stop.load(Ordering::Relaxed) {
        match s.read(&mut buf) {
            Ok(0) => break,
            Ok(n) => {
                let now = clock.now_ns();
                dec.push(&buf[..n]);
                while let Ok(Some(f)) = dec.next_frame() {
                    if f.header.device_name.as_bytes() == device.as_bytes() {
                        let t = f.header.timestamp.to_nanos();
                        shared.hist.lock().expect("hist lock").add((now - t) as f64 / 1e3);
                        shared.received.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

/// Run the soak; `progress` gets each row as it completes and returns false to stop early.
pub fn soak(o: &SoakOptions, progress: &mut dyn FnMut(&SoakRow) -> bool) -> Result<SoakReport, ServiceError> {
    let sc = soak_scenario(o.rate_hz, o.segment_s)?;
    let rec = tiptrack_sim::simulate(&sc, o.seed);
    let mut tools: Vec<String> = rec.samples.iter().map(|s| s.device.to_string()).collect();
    tools.sort();
    tools.dedup();
    let period_ns = (o.segment_s * 1e9).round() as i64;
    let standin = spawn_standin(
        &rec,
        StandInOptions { listen: "127.0.0.1:0".into(), realtime: true, log: false, repeat_every_ns: Some(period_ns), ..Default::default() },
    )?;
    let mut config = config_for_recording(&rec, &standin.local_addr().to_string());
    drop(rec);
    config.listen = "127.0.0.1:0".into();
    config.output_mode = OutputMode::OnArrival;
    config.record = Some(o.record.display().to_string());
    config.log = false;
    // Two seconds of output (TRANSFORM + covariance STRING per sample) per client.
    let per_s = tools.len() as f64 * o.rate_hz.unwrap_or(60.0) * 2.0;
    config.client_queue = config.client_queue.max((2.0 * per_s) as usize);
    let device = config.output_device.clone();
    let service = spawn(config, ServeOptions::default())?;
    let clock = service.clock();
    let stop = Arc::new(AtomicBool::new(false));
    let shared: Vec<Arc<ClientShared>> =
        (0..o.clients).map(|_| Arc::new(ClientShared { hist: Mutex::new(Hist::new()), received: AtomicU64::new(0) })).collect();
    let threads: Vec<_> = shared
        .iter()
        .map(|sh| {
            let (sh, stop, addr, device) = (sh.clone(), stop.clone(), service.listen_addr(), device.clone());
            std::thread::spawn(move || client(addr, clock, device, sh, stop))
        })
        .collect();

    let start = Instant::now();
    let end = start + Duration::from_secs_f64(o.minutes * 60.0);
    let mut rows = Vec::new();
    let mut rss = Vec::new();
    let mut next_rss = start;
    let mut row_hist = Hist::new();
    let (mut last_sent, mut last_frames, mut last_recv, mut last_cpu) = (0u64, 0u64, 0u64, cpu_s());
    let mut row_end = start + Duration::from_secs_f64(o.row_s);
    loop {
        let now = Instant::now();
        if now >= next_rss {
            if let Some(m) = rss_mb() {
                rss.push((now.duration_since(start).as_secs_f64(), m));
            }
            next_rss += Duration::from_secs_f64(o.rss_every_s);
        }
        if now >= row_end || now >= end {
            row_hist.clear();
            for sh in &shared {
                let mut h = sh.hist.lock().expect("hist lock");
                row_hist.merge(&h);
                h.clear();
            }
            let (sent, frames) = (standin.messages_sent(), service.frames_processed());
            let recv: u64 = shared.iter().map(|s| s.received.load(Ordering::Relaxed)).sum();
            let row = SoakRow {
                row: rows.len() as u32 + 1,
                t_s: now.duration_since(start).as_secs_f64(),
                rss_mb: rss_mb().unwrap_or(f64::NAN),
                sent: sent - last_sent,
                frames_in: frames - last_frames,
                outputs_received: recv - last_recv,
                latency_p50_us: row_hist.quantile(0.5),
                latency_p99_us: row_hist.quantile(0.99),
                latency_p999_us: row_hist.quantile(0.999),
                latency_max_us: row_hist.max_us,
                load_avg_1m: load_avg(),
                cpu_s: cpu_s() - last_cpu,
            };
            last_cpu += row.cpu_s;
            (last_sent, last_frames, last_recv) = (sent, frames, recv);
            row_end += Duration::from_secs_f64(o.row_s);
            let go_on = progress(&row);
            rows.push(row);
            if !go_on || now >= end {
                break;
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }

    // Upstream ends first: the service reads what is in flight to the peer's close, so
    // everything sent can be accounted for.
    standin.stop();
    let standin_summary = standin.join()?;
    let sent = standin_summary.messages_sent;
    // A starved service (a loaded machine) may hold a backlog in its socket: wait while it
    // makes progress (bounded), so that `in_flight_at_stop` is what it really could not read.
    let (mut seen, mut progress_at) = (service.frames_processed(), Instant::now());
    let give_up = Instant::now() + Duration::from_secs(300);
    while seen < sent && progress_at.elapsed() < Duration::from_secs(5) && Instant::now() < give_up {
        std::thread::sleep(Duration::from_millis(20));
        let now = service.frames_processed();
        if now > seen {
            (seen, progress_at) = (now, Instant::now());
        }
    }
    service.stop();
    let summary: ServeSummary = service.join()?;
    stop.store(true, Ordering::Relaxed);
    for t in threads {
        let _ = t.join().map_err(|p| ServiceError::Thread(panic_text(&p)))?;
    }

    let recording_bytes = std::fs::metadata(&o.record).map(|m| m.len()).unwrap_or(0);
    let t_replay = Instant::now();
    let replay = replay_each(&o.record, by_name, |_| {})?;
    let replay_s = t_replay.elapsed().as_secs_f64();

    let refused_transport = summary
        .sensors
        .iter()
        .map(|s| s.counters.malformed + s.counters.bad_crc + s.counters.invalid_status)
        .sum::<u64>()
        + summary.connections.values().map(|c| c.unknown_device).sum::<u64>();
    let refused_estimator =
        summary.sensors.iter().filter_map(|s| s.estimator.as_ref()).map(|e| e.rejected + e.duplicates).sum::<u64>();
    let warm = rss.iter().find(|(t, _)| *t >= o.warmup_s).or(rss.first()).map_or(f64::NAN, |r| r.1);
    let rss_end = rss.last().map_or(f64::NAN, |r| r.1);
    let rss_max = rss.iter().filter(|(t, _)| *t >= o.warmup_s).map(|r| r.1).fold(warm, f64::max);
    let client_dropped = summary.clients.connected.iter().chain(&summary.clients.finished).map(|c| c.dropped).sum();
    Ok(SoakReport {
        minutes: o.minutes,
        rate_hz: o.rate_hz,
        tools,
        clients: o.clients,
        p99_latency_us_max: rows.iter().map(|r| r.latency_p99_us).filter(|v| v.is_finite()).fold(f64::NAN, f64::max),
        rows,
        rss_warm_mb: warm,
        rss_end_mb: rss_end,
        rss_max_after_warmup_mb: rss_max,
        rss_growth_mb: rss_end - warm,
        rss,
        sent,
        frames_in: summary.frames,
        frames_recorded: replay.frames,
        lost: summary.frames.saturating_sub(replay.frames),
        in_flight_at_stop: sent.saturating_sub(summary.frames),
        refused: refused_transport + refused_estimator,
        refused_transport,
        refused_estimator,
        outputs_sent: summary.outputs_sent,
        outputs_received: shared.iter().map(|s| s.received.load(Ordering::Relaxed)).collect(),
        client_dropped,
        recording_bytes,
        replay_outputs: replay.outputs_count,
        replay_bit_exact: replay.outputs_count == summary.outputs_sent && replay.outputs_digest == summary.outputs_digest,
        replay_s,
    })
}

impl SoakRow {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("row serialises")
    }
}

impl SoakReport {
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("report serialises")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_quantiles() {
        let mut h = Hist::new();
        for us in 1..=1000 {
            h.add(us as f64 - 0.5);
        }
        assert_eq!(h.quantile(0.5), 500.0);
        assert_eq!(h.quantile(0.99), 990.0);
        h.add(250_000.0);
        assert_eq!(h.quantile(1.0), 250_000.0);
        assert_eq!(h.n, 1001);
    }
}
