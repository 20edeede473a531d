//! The upstream side: one task per configured server (PlusServer), connecting as a client.
//!
//! Right after connecting it sends one header-version-2 STATUS, because PlusServer only adds
//! `TransformStatus` metadata for clients that have sent a v2 message (Slicer does the same).
//! Every complete message goes to the engine with its arrival time on the reference clock,
//! taken when the read that completed it returned. The channel to the engine is bounded and
//! the send waits: a busy engine slows the socket down (TCP back-pressure) instead of losing
//! samples. A connection that fails or ends is retried with exponential back-off, reset after a
//! connection that delivered data.

use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tiptrack_igtl::{Content, Limits, Message, Status};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::{mpsc, watch};

use crate::clock::RefClock;
use crate::config::ServiceConfig;
use crate::framing::RawFramer;
use crate::log::Log;

#[derive(Debug)]
pub enum UpEvent {
    Connected { conn: u32, t_ns: i64, peer: String },
    Frame { conn: u32, arrival_ns: i64, raw: Vec<u8> },
    Closed { conn: u32, t_ns: i64, reason: String },
}

/// The v2 hello; any v2 message would do, STATUS OK is what Slicer sends.
pub fn hello() -> Vec<u8> {
    let mut m = Message::new("tiptrack", Content::Status(Status::ok())).expect("short name");
    m.version = 2;
    m.metadata.push_str("Sender", "tiptrack");
    m.encode().expect("hello encodes")
}

pub async fn upstream_loop(
    addr: String,
    ids: Arc<AtomicU32>,
    tx: mpsc::Sender<UpEvent>,
    clock: RefClock,
    config: Arc<ServiceConfig>,
    mut stop: watch::Receiver<bool>,
    log: Log,
) {
    let initial = Duration::from_millis(config.reconnect_initial_ms);
    let max = Duration::from_millis(config.reconnect_max_ms);
    let mut backoff = initial;
    let mut failures = 0u64;
    while !*stop.borrow() {
        let connect = tokio::time::timeout(Duration::from_millis(config.connect_timeout_ms), TcpStream::connect(&addr));
        let stream = tokio::select! {
            r = connect => r,
            _ = stop.changed() => return,
        };
        match stream {
            Ok(Ok(stream)) => {
                failures = 0;
                let conn = ids.fetch_add(1, Ordering::Relaxed);
                let peer = stream.peer_addr().map(|a| a.to_string()).unwrap_or_else(|_| addr.clone());
                log.info(&format!("connected to {peer} (connection {conn})"));
                if tx.send(UpEvent::Connected { conn, t_ns: clock.now_ns(), peer }).await.is_err() {
                    return;
                }
                let (reason, got_data) = run_connection(stream, conn, &tx, clock, &config, &mut stop).await;
                log.info(&format!("connection {conn} to {addr} closed: {reason}"));
                let _ = tx.send(UpEvent::Closed { conn, t_ns: clock.now_ns(), reason }).await;
                if got_data {
                    backoff = initial;
                }
            }
            Ok(Err(e)) => {
                failures += 1;
                // First failure, then every tenth: a missing PlusServer should not flood the console.
                if failures == 1 || failures % 10 == 0 {
                    log.warn(&format!("cannot connect to {addr}: {e} (attempt {failures}, retrying)"));
                }
            }
            Err(_) => {
                failures += 1;
                log.warn(&format!("connect to {addr} timed out after {} ms", config.connect_timeout_ms));
            }
        }
        if *stop.borrow() {
            return;
        }
        tokio::select! {
            _ = tokio::time::sleep(backoff) => {}
            _ = stop.changed() => return,
        }
        backoff = (backoff * 2).min(max);
    }
}

/// Returns why the connection ended and whether it delivered any message.
async fn run_connection(
    mut stream: TcpStream,
    conn: u32,
    tx: &mpsc::Sender<UpEvent>,
    clock: RefClock,
    config: &ServiceConfig,
    stop: &mut watch::Receiver<bool>,
) -> (String, bool) {
    let _ = stream.set_nodelay(true);
    if let Err(e) = stream.write_all(&hello()).await {
        return (format!("sending the v2 hello failed: {e}"), false);
    }
    let mut framer = RawFramer::new(Limits { max_body_size: config.max_message_bytes });
    let mut buf = vec![0u8; 64 * 1024];
    let mut got = false;
    // A peer that vanished without a FIN (cable pulled, host powered off) or that dribbles bytes
    // never completing a message looks like silence: after `upstream_timeout_ms` without a
    // complete message the connection is taken for dead and the loop reconnects (as PLUS's own
    // OpenIGTLink client does on a receive timeout).
    let silence = Duration::from_millis(config.upstream_timeout_ms);
    let mut last_message = tokio::time::Instant::now();
    loop {
        let n = tokio::select! {
            r = stream.read(&mut buf) => match r {
                Ok(0) => return ("peer closed".into(), got),
                Ok(n) => n,
                Err(e) => return (format!("read error: {e}"), got),
            },
            _ = tokio::time::sleep_until(last_message + silence) => {
                return (format!("no complete message for {} ms (peer silent, gone without closing, or too slow)", config.upstream_timeout_ms), got);
            }
            _ = stop.changed() => return ("shutdown".into(), got),
        };
        let arrival_ns = clock.now_ns();
        framer.push(&buf[..n]);
        loop {
            match framer.next_raw() {
                Ok(Some(raw)) => {
                    got = true;
                    last_message = tokio::time::Instant::now();
                    if tx.send(UpEvent::Frame { conn, arrival_ns, raw }).await.is_err() {
                        return ("engine stopped".into(), got);
                    }
                }
                Ok(None) => break,
                Err(e) => return (format!("malformed input: {e}"), got),
            }
        }
    }
}
