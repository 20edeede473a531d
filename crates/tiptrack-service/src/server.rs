//! The listening side: Slicer (or any OpenIGTLink client) connects here and receives the fused
//! tip and the status messages.
//!
//! Slow clients never stall the engine or each other: the engine only ever appends to a
//! per-client bounded queue, under a lock held for a few instructions, and never waits on a
//! socket. Each client has its own task that writes its queue out.
//! - Queue full, policy `drop-oldest` (default): the oldest queued message is dropped and counted
//!   in that client's `dropped`; a viewer wants the newest pose, not a backlog.
//! - Queue full, policy `disconnect`: the client is closed ("queue overflow").
//! - A socket that accepts no bytes for `client_write_timeout_ms` is closed ("write timeout"),
//!   whatever the policy, so a hung peer does not hold a task and a queue forever.
//! - Input from a client is framed like any other: a framing error (e.g. BODY_SIZE over the
//!   limit) closes that client only, with the reason logged and counted.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde::Serialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::Notify;

use crate::config::{OverflowPolicy, ServiceConfig};
use crate::framing::RawFramer;
use crate::log::Log;
use crate::output::{Outgoing, Versions};

/// One connected client as seen by the engine.
pub struct ClientSlot {
    pub id: u64,
    pub peer: SocketAddr,
    queue: Mutex<VecDeque<Arc<Vec<u8>>>>,
    capacity: usize,
    policy: OverflowPolicy,
    notify: Notify,
    closed: AtomicBool,
    close_reason: Mutex<Option<String>>,
    /// The client has sent a header-version-2 message, so it gets version 2 (with metadata).
    v2: AtomicBool,
    dropped: AtomicU64,
    sent: AtomicU64,
    received: AtomicU64,
}

impl ClientSlot {
    pub fn new(id: u64, peer: SocketAddr, capacity: usize, policy: OverflowPolicy) -> Self {
        ClientSlot {
            id,
            peer,
            queue: Mutex::new(VecDeque::new()),
            capacity,
            policy,
            notify: Notify::new(),
            closed: AtomicBool::new(false),
            close_reason: Mutex::new(None),
            v2: AtomicBool::new(false),
            dropped: AtomicU64::new(0),
            sent: AtomicU64::new(0),
            received: AtomicU64::new(0),
        }
    }

    fn push(&self, m: &Outgoing) {
        if self.closed.load(Ordering::Relaxed) {
            return;
        }
        let Some(bytes) = m.for_client(self.v2.load(Ordering::Relaxed)).cloned() else { return };
        let mut q = self.queue.lock().expect("client queue lock");
        if q.len() >= self.capacity {
            match self.policy {
                OverflowPolicy::DropOldest => {
                    q.pop_front();
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
                OverflowPolicy::Disconnect => {
                    drop(q);
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                    self.close("queue overflow");
                    return;
                }
            }
        }
        q.push_back(bytes);
        drop(q);
        self.notify.notify_one();
    }

    fn take_all(&self) -> Vec<Arc<Vec<u8>>> {
        self.queue.lock().expect("client queue lock").drain(..).collect()
    }

    fn close(&self, reason: &str) {
        let mut r = self.close_reason.lock().expect("close reason lock");
        if r.is_none() {
            *r = Some(reason.into());
        }
        self.closed.store(true, Ordering::Relaxed);
        self.notify.notify_one();
    }

    fn stats(&self) -> ClientStats {
        ClientStats {
            id: self.id,
            peer: self.peer.to_string(),
            header_v2: self.v2.load(Ordering::Relaxed),
            sent: self.sent.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            received: self.received.load(Ordering::Relaxed),
            close_reason: self.close_reason.lock().expect("close reason lock").clone(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ClientStats {
    pub id: u64,
    pub peer: String,
    pub header_v2: bool,
    /// Messages written to the socket.
    pub sent: u64,
    /// Messages dropped from a full queue.
    pub dropped: u64,
    /// Messages the client sent us.
    pub received: u64,
    pub close_reason: Option<String>,
}

#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize)]
pub struct ClientsSummary {
    pub accepted: u64,
    /// Peer IP not on the allow-list.
    pub rejected_not_allowed: u64,
    /// `max_clients` reached.
    pub rejected_full: u64,
    /// Closed because their input could not be framed.
    pub closed_malformed: u64,
    pub connected: Vec<ClientStats>,
    pub finished: Vec<ClientStats>,
}

/// All connected clients.
pub struct Clients {
    slots: Mutex<Vec<Arc<ClientSlot>>>,
    finished: Mutex<Vec<ClientStats>>,
    next_id: AtomicU64,
    accepted: AtomicU64,
    rejected_not_allowed: AtomicU64,
    rejected_full: AtomicU64,
    closed_malformed: AtomicU64,
}

impl Clients {
    pub fn new() -> Arc<Self> {
        Arc::new(Clients {
            slots: Mutex::new(Vec::new()),
            finished: Mutex::new(Vec::new()),
            next_id: AtomicU64::new(1),
            accepted: AtomicU64::new(0),
            rejected_not_allowed: AtomicU64::new(0),
            rejected_full: AtomicU64::new(0),
            closed_malformed: AtomicU64::new(0),
        })
    }

    /// The header versions the open clients read (neither when none is connected).
    pub fn versions(&self) -> Versions {
        let slots = self.slots.lock().expect("clients lock");
        let open = slots.iter().filter(|s| !s.closed.load(Ordering::Relaxed));
        let (mut v1, mut v2) = (false, false);
        for s in open {
            if s.v2.load(Ordering::Relaxed) {
                v2 = true;
            } else {
                v1 = true;
            }
        }
        Versions { v1, v2 }
    }

    /// Never blocks on a socket.
    pub fn broadcast(&self, messages: &[Outgoing]) {
        let slots = self.slots.lock().expect("clients lock").clone();
        for s in &slots {
            for m in messages {
                s.push(m);
            }
        }
    }

    pub fn len(&self) -> usize {
        self.slots.lock().expect("clients lock").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn close_all(&self, reason: &str) {
        for s in self.slots.lock().expect("clients lock").iter() {
            s.close(reason);
        }
    }

    pub fn summary(&self) -> ClientsSummary {
        ClientsSummary {
            accepted: self.accepted.load(Ordering::Relaxed),
            rejected_not_allowed: self.rejected_not_allowed.load(Ordering::Relaxed),
            rejected_full: self.rejected_full.load(Ordering::Relaxed),
            closed_malformed: self.closed_malformed.load(Ordering::Relaxed),
            connected: self.slots.lock().expect("clients lock").iter().map(|s| s.stats()).collect(),
            finished: self.finished.lock().expect("finished lock").clone(),
        }
    }

    fn remove(&self, id: u64) {
        let mut slots = self.slots.lock().expect("clients lock");
        if let Some(pos) = slots.iter().position(|s| s.id == id) {
            let s = slots.remove(pos);
            self.finished.lock().expect("finished lock").push(s.stats());
        }
    }
}

/// Accept clients until the listener task is aborted.
pub async fn accept_loop(listener: TcpListener, clients: Arc<Clients>, config: Arc<ServiceConfig>, log: Log) {
    loop {
        let (stream, peer) = match listener.accept().await {
            Ok(x) => x,
            Err(e) => {
                // EMFILE and the like: back off instead of spinning.
                log.warn(&format!("accept failed: {e}"));
                tokio::time::sleep(Duration::from_millis(100)).await;
                continue;
            }
        };
        if !config.allow.is_empty() && !config.allow.contains(&peer.ip()) {
            clients.rejected_not_allowed.fetch_add(1, Ordering::Relaxed);
            log.warn(&format!("rejected client {peer}: not on the allow-list"));
            continue;
        }
        if clients.len() >= config.max_clients {
            clients.rejected_full.fetch_add(1, Ordering::Relaxed);
            log.warn(&format!("rejected client {peer}: max_clients = {} reached", config.max_clients));
            continue;
        }
        let _ = stream.set_nodelay(true);
        let id = clients.next_id.fetch_add(1, Ordering::Relaxed);
        let slot = Arc::new(ClientSlot::new(id, peer, config.client_queue, config.on_overflow));
        clients.slots.lock().expect("clients lock").push(slot.clone());
        clients.accepted.fetch_add(1, Ordering::Relaxed);
        log.info(&format!("client {peer} connected"));
        let (clients, config, log) = (clients.clone(), config.clone(), log);
        tokio::spawn(async move {
            let reason = serve_client(stream, &slot, &clients, &config).await;
            slot.close(&reason);
            log.info(&format!("client {peer} closed: {reason}"));
            clients.remove(slot.id);
        });
    }
}

/// Write the client's queue, read (and check) what it sends; returns why it ended.
async fn serve_client(stream: TcpStream, slot: &ClientSlot, clients: &Clients, config: &ServiceConfig) -> String {
    let (mut rd, mut wr) = stream.into_split();
    let mut framer = RawFramer::new(tiptrack_igtl::Limits { max_body_size: config.max_message_bytes });
    let mut buf = vec![0u8; 16 * 1024];
    let write_timeout = Duration::from_millis(config.client_write_timeout_ms);
    let mut batch = Vec::new();
    loop {
        let queued = slot.take_all();
        if !queued.is_empty() {
            batch.clear();
            for m in &queued {
                batch.extend_from_slice(m);
            }
            match tokio::time::timeout(write_timeout, wr.write_all(&batch)).await {
                Ok(Ok(())) => slot.sent.fetch_add(queued.len() as u64, Ordering::Relaxed),
                Ok(Err(e)) => return format!("write error: {e}"),
                Err(_) => return format!("write timeout ({} ms)", config.client_write_timeout_ms),
            };
            continue;
        }
        if slot.closed.load(Ordering::Relaxed) {
            return slot.close_reason.lock().expect("close reason lock").clone().unwrap_or_else(|| "closed".into());
        }
        tokio::select! {
            _ = slot.notify.notified() => {}
            r = rd.read(&mut buf) => match r {
                Ok(0) => return "peer closed".into(),
                Ok(n) => {
                    framer.push(&buf[..n]);
                    loop {
                        match framer.next_raw() {
                            Ok(Some(raw)) => {
                                slot.received.fetch_add(1, Ordering::Relaxed);
                                // Header version is the first u16: any v2 message upgrades the client.
                                if raw[0..2] == [0, 2] {
                                    slot.v2.store(true, Ordering::Relaxed);
                                }
                            }
                            Ok(None) => break,
                            Err(e) => {
                                clients.closed_malformed.fetch_add(1, Ordering::Relaxed);
                                return format!("malformed input: {e}");
                            }
                        }
                    }
                }
                Err(e) => return format!("read error: {e}"),
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(k: u8) -> Outgoing {
        Outgoing { v1: Some(Arc::new(vec![k])), v2: Some(Arc::new(vec![k, 2])) }
    }

    #[test]
    fn full_queue_drops_oldest_or_disconnects() {
        let peer: SocketAddr = "127.0.0.1:1".parse().unwrap();
        let s = ClientSlot::new(1, peer, 2, OverflowPolicy::DropOldest);
        for k in 0..5 {
            s.push(&msg(k));
        }
        assert_eq!(s.take_all().iter().map(|m| m[0]).collect::<Vec<_>>(), vec![3, 4]);
        assert_eq!(s.stats().dropped, 3);
        s.v2.store(true, Ordering::Relaxed);
        s.push(&msg(9));
        assert_eq!(*s.take_all()[0], vec![9, 2], "a v2 client gets the v2 encoding");

        let d = ClientSlot::new(2, peer, 2, OverflowPolicy::Disconnect);
        for k in 0..3 {
            d.push(&msg(k));
        }
        assert!(d.closed.load(Ordering::Relaxed));
        assert_eq!(d.stats().close_reason.as_deref(), Some("queue overflow"));
        d.push(&msg(7));
        assert_eq!(d.take_all().len(), 2, "nothing is queued after the close");
    }
}
