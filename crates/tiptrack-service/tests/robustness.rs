//! Misbehaving peers cost only their own connection: a client that never reads, a client that
//! sends a hostile header, a peer not on the allow-list; and an upstream server that goes away
//! and comes back (stale status, reconnect with back-off).

mod common;

use std::io::Write;
use std::time::Duration;

use common::{named, short_recording, TestClient};
use tiptrack_igtl::Content;
use tiptrack_service::{config_for_recording, spawn, spawn_standin, ServeOptions, StandInOptions};

fn standin_on(rec: &tiptrack_sim::Recording, listen: &str) -> tiptrack_service::StandInHandle {
    spawn_standin(rec, StandInOptions { listen: listen.into(), realtime: true, log: false, ..Default::default() })
        .unwrap()
}

#[test]
fn bad_clients_and_a_vanishing_server() {
    let rec = short_recording(4.0, 11);
    let a = standin_on(&rec, "127.0.0.1:0");
    let port = a.local_addr().port();
    let mut config = config_for_recording(&rec, &a.local_addr().to_string());
    config.listen = "127.0.0.1:0".into();
    config.log = false;
    config.reconnect_initial_ms = 50;
    config.reconnect_max_ms = 200;
    config.max_message_bytes = 4096;
    let service = spawn(config.clone(), ServeOptions::default()).unwrap();

    let mut good = TestClient::connect(service.listen_addr(), true);
    let _silent = TestClient::connect(service.listen_addr(), false); // never reads
    let mut hostile = TestClient::connect(service.listen_addr(), false);
    let mut header = tiptrack_service::client::hello();
    header[42..50].copy_from_slice(&(1u64 << 33).to_be_bytes()); // BODY_SIZE 8 GiB
    hostile.stream.write_all(&header[..58]).unwrap();
    assert!(hostile.closed_within(Duration::from_secs(2)), "hostile client must be closed");

    let before = good.collect(Duration::from_secs(3), |m| named(m, "TipToReference").count() >= 30);
    assert!(named(&before, "TipToReference").count() >= 30);

    // The server goes away: the sensor turns stale, the service keeps serving and retries.
    a.stop();
    drop(a);
    let gone = good.collect(Duration::from_secs(3), |m| {
        named(m, "opticalStatus").any(|s| match &s.content {
            Content::String(s) => s.as_str().unwrap().contains("\"stale\":true"),
            _ => false,
        })
    });
    assert!(named(&gone, "opticalStatus").count() > 0, "status keeps coming while upstream is down");
    // It comes back on the same port; the service reconnects by itself.
    let b = standin_on(&rec, &format!("127.0.0.1:{port}"));
    let back = good.collect(Duration::from_secs(4), |m| named(m, "TipToReference").count() >= 10);
    assert!(named(&back, "TipToReference").count() >= 10, "outputs resume after reconnect");
    service.stop();
    let s = service.join().unwrap();
    b.stop();
    assert!(s.connections.len() >= 2, "reconnected: {:?}", s.connections);
    assert_eq!(s.clients.closed_malformed, 1);
    let first = s.connections.values().next().unwrap();
    assert_eq!(first.close_reason.as_deref(), Some("peer closed"));

    // Allow-list: a peer not on it is refused at accept and counted.
    let mut strict = config;
    strict.allow = vec!["10.9.8.7".parse().unwrap()];
    strict.connect = vec![];
    let service = spawn(strict, ServeOptions::default()).unwrap();
    let mut refused = TestClient::connect(service.listen_addr(), true);
    assert!(refused.closed_within(Duration::from_secs(2)));
    service.stop();
    let s = service.join().unwrap();
    assert_eq!((s.clients.rejected_not_allowed, s.clients.accepted), (1, 0));
}
