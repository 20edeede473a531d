//! Fault injection, one test per row of docs/reliability.md's table: each on loopback, bounded,
//! ending on its own. Every test checks that the service stayed up, counted what happened,
//! recovered without a restart, and lost nothing it had recorded. (SIGKILL during recording:
//! tests/crash.rs; the disk filling up and SIGTERM: tests/faults_process.rs.)

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use common::{circle, fake_config, named, recorded_frames, temp_dir, transform, utc_ns, FakePlus, TestClient};
use tiptrack_igtl::{Content, Message, StringMessage};
use tiptrack_service::{spawn, ServeOptions, ServeSummary, ServiceHandle};

const TOOLS: [&str; 2] = ["StylusToTracker", "EM1ToEmTracker"];

/// `n` frames (the two tools in turn), stamped now, one every `gap`; returns how many were written.
fn stream_frames(s: &mut TcpStream, n: usize, gap: Duration) -> usize {
    for k in 0..n {
        let t = utc_ns();
        if s.write_all(&transform(TOOLS[k % 2], t, circle(t))).is_err() {
            return k;
        }
        std::thread::sleep(gap);
    }
    n
}

fn wait_until(within: Duration, what: &str, cond: impl Fn() -> bool) {
    let end = Instant::now() + within;
    while !cond() {
        assert!(Instant::now() < end, "not within {within:?}: {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn stop(h: ServiceHandle) -> ServeSummary {
    h.stop();
    h.join().unwrap()
}

fn outputs(c: &mut TestClient, n: usize, within: Duration) -> usize {
    named(&c.collect(within, |m| named(m, "TipToReference").count() >= n), "TipToReference").count()
}

#[test]
fn plus_killed_and_restarted_mid_stream() {
    let dir = temp_dir("fault-restart");
    let a = FakePlus::bind();
    let addr = a.addr();
    let mut config = fake_config(&addr);
    config.record = Some(dir.join("r.ttrec").display().to_string());
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut client = TestClient::connect(service.listen_addr(), true);
    let mut up = a.accept(Duration::from_secs(3));
    let first = stream_frames(&mut up, 200, Duration::from_micros(500));
    wait_until(Duration::from_secs(3), "first frames processed", || service.frames_processed() == first as u64);
    // Killed: the socket and the listening port go away at once.
    drop(up);
    drop(a);
    std::thread::sleep(Duration::from_millis(300)); // a few refused reconnects
    let b = FakePlus { listener: std::net::TcpListener::bind(&addr).unwrap() };
    let mut up = b.accept(Duration::from_secs(3));
    let _ = client.collect(Duration::from_millis(100), |_| false);
    let second = stream_frames(&mut up, 200, Duration::from_micros(500));
    assert!(outputs(&mut client, 20, Duration::from_secs(3)) >= 20, "outputs resume after the restart");
    wait_until(Duration::from_secs(3), "all frames processed", || service.frames_processed() == (first + second) as u64);
    let s = stop(service);
    assert_eq!(s.connections.len(), 2, "{:?}", s.connections);
    let c1 = s.connections.values().next().unwrap();
    assert!(c1.close_reason.as_deref().is_some_and(|r| r.contains("peer closed") || r.contains("reset")), "{c1:?}");
    assert_eq!(s.frames, 400);
    assert_eq!(recorded_frames(&dir.join("r.ttrec")), 400, "nothing sent is missing from the recording");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn half_open_upstream_is_closed_and_reconnected() {
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.upstream_timeout_ms = 300;
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut up = plus.accept(Duration::from_secs(3));
    let first = stream_frames(&mut up, 50, Duration::from_micros(500));
    // The peer vanishes without a FIN: from the service's side, silence on an open socket.
    let t0 = Instant::now();
    let mut again = plus.accept(Duration::from_secs(3));
    let took = t0.elapsed();
    // The service closed the dead connection itself (we read its FIN).
    up.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let mut b = [0u8; 1024];
    assert!(matches!(up.read(&mut b), Ok(0) | Err(_)), "the service closes the silent connection");
    let second = stream_frames(&mut again, 50, Duration::from_micros(500));
    wait_until(Duration::from_secs(3), "frames after reconnect", || service.frames_processed() == (first + second) as u64);
    let s = stop(service);
    let c1 = s.connections.values().next().unwrap();
    assert!(c1.close_reason.as_deref().unwrap().contains("no complete message for 300 ms"), "{c1:?}");
    assert!(took >= Duration::from_millis(250), "closed after the timeout, not before: {took:?}");
    assert_eq!(s.sensors[0].counters.valid + s.sensors[1].counters.valid, 100);
}

#[test]
fn slowloris_peers_cost_only_their_own_connection() {
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.upstream_timeout_ms = 1500;
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut good = TestClient::connect(service.listen_addr(), true);
    // A client that sends its hello one byte a second.
    let mut slow_client = TestClient::connect(service.listen_addr(), false);
    let hello = tiptrack_service::client::hello();
    let mut up = plus.accept(Duration::from_secs(3));
    let first = stream_frames(&mut up, 20, Duration::from_micros(500));
    // The upstream peer starts a message and sends one byte a second of it.
    let msg = transform(TOOLS[0], utc_ns(), circle(0));
    let feeder = std::thread::spawn({
        let mut up = up.try_clone().unwrap();
        move || {
            for &b in msg.iter().take(3) {
                if up.write_all(&[b]).is_err() {
                    break;
                }
                std::thread::sleep(Duration::from_secs(1));
            }
        }
    });
    let mut second = plus.accept(Duration::from_secs(4));
    for &b in hello.iter().take(2) {
        slow_client.stream.write_all(&[b]).unwrap();
    }
    let n = stream_frames(&mut second, 200, Duration::from_micros(500));
    assert!(outputs(&mut good, 50, Duration::from_secs(3)) >= 50, "the good client is served throughout");
    feeder.join().unwrap();
    wait_until(Duration::from_secs(3), "frames after reconnect", || service.frames_processed() >= (first + n) as u64);
    let s = stop(service);
    let c1 = s.connections.values().next().unwrap();
    assert!(c1.close_reason.as_deref().unwrap().contains("no complete message for 1500 ms"), "{c1:?}");
    assert_eq!(s.clients.closed_malformed, 0);
    assert_eq!(s.clients.accepted, 2, "the slow client is a client like any other (max_clients bounds them)");
    assert_eq!(s.frames, (first + n) as u64, "the partial message is not a frame");
}

#[test]
fn a_client_that_stops_reading_costs_only_itself() {
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.client_write_timeout_ms = 500;
    config.client_queue = 200_000; // no drops: what closes the silent client is its socket
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut good = TestClient::connect(service.listen_addr(), true);
    let _silent = TestClient::connect(service.listen_addr(), true); // never reads again
    let mut up = plus.accept(Duration::from_secs(3));
    std::thread::sleep(Duration::from_millis(100));
    // 20 000 samples as fast as the socket takes them: ~10 MB of output per client, more than
    // loopback buffers hold. Stamped as they are encoded (a slow test machine must not make
    // them late).
    for _ in 0..20 {
        let t = utc_ns() - 1_000_000;
        let chunk: Vec<u8> = (0..1000).flat_map(|k| transform(TOOLS[k % 2], t + k as i64 * 1000, circle(t))).collect();
        up.write_all(&chunk).unwrap();
    }
    let got = good.collect(Duration::from_secs(20), |m| named(m, "TipToReference").count() >= 19_990);
    // Longer than the write timeout after the last output: the silent client's write has been
    // blocked that long by then, however fast the service got through the samples.
    let got = [got, good.collect(Duration::from_millis(1200), |_| false)].concat();
    let s = stop(service);
    let all: Vec<_> = s.clients.connected.iter().chain(&s.clients.finished).collect();
    let silent = all.iter().find(|c| c.close_reason.as_deref().is_some_and(|r| r.contains("write timeout"))).unwrap_or_else(|| panic!("silent client closed: {all:?} {:?} {:?}", s.connections, s.sensors));
    assert_eq!(silent.dropped, 0);
    assert!(s.outputs_sent >= 19_990, "{} outputs", s.outputs_sent);
    assert_eq!(named(&got, "TipToReference").count() as u64, s.outputs_sent, "the reading client got every output");
    assert!(all.iter().all(|c| c.dropped == 0), "{all:?}");
}

#[test]
fn a_hundred_clients_at_once() {
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.max_clients = 64;
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut up = plus.accept(Duration::from_secs(3));
    let addr = service.listen_addr();
    let feeder = std::thread::spawn(move || stream_frames(&mut up, 3000, Duration::from_micros(1000)));
    let mut clients: Vec<TestClient> = (0..100).map(|_| TestClient::connect(addr, true)).collect();
    let mut served = 0;
    let mut refused = 0;
    for c in &mut clients {
        let m = c.collect(Duration::from_secs(3), |m| named(m, "TipToReference").count() >= 1);
        if named(&m, "TipToReference").count() >= 1 {
            served += 1;
        } else if c.closed_within(Duration::from_millis(200)) {
            refused += 1;
        }
    }
    assert_eq!((served, refused), (64, 36));
    // They leave; the slots are free again.
    drop(clients);
    std::thread::sleep(Duration::from_millis(300));
    let mut late = TestClient::connect(addr, true);
    assert!(outputs(&mut late, 5, Duration::from_secs(3)) >= 5, "a client after the crowd is served");
    let sent = feeder.join().unwrap();
    let s = stop(service);
    assert_eq!((s.clients.accepted, s.clients.rejected_full), (65, 36));
    assert!(s.frames <= sent as u64 && s.frames > 0);
}

#[test]
fn timestamps_jumping_an_hour_ahead_and_back() {
    let plus = FakePlus::bind();
    let config = fake_config(&plus.addr());
    let service = spawn(config, ServeOptions { keep_outputs: true, ..Default::default() }).unwrap();
    let mut up = plus.accept(Duration::from_secs(3));
    let hour = 3_600_000_000_000i64;
    let mut sent = 0;
    for (phase, jump) in [(0, 0), (1, hour), (2, 0)] {
        for k in 0..200 {
            let t = utc_ns();
            // Only the optical tool's clock jumps; the EM tool goes on.
            let stamp = if k % 2 == 0 { t + jump } else { t };
            up.write_all(&transform(TOOLS[k % 2], stamp, circle(t))).unwrap();
            sent += 1;
            std::thread::sleep(Duration::from_micros(500));
        }
        let _ = phase;
    }
    wait_until(Duration::from_secs(3), "all frames processed", || service.frames_processed() == sent);
    let s = stop(service);
    let optical = s.sensors[0].estimator.as_ref().unwrap();
    assert_eq!(s.sensors[0].counters.valid, 300, "transport took them all");
    assert!(optical.rejected >= 100, "the hour-ahead samples are refused: {optical:?}");
    assert!(optical.updates >= 150, "before and after the jump they are used: {optical:?}");
    // No output was extrapolated an hour: every output is finite and near the circle.
    for o in &s.outputs {
        let p = [o.tip_to_reference[0][3], o.tip_to_reference[1][3], o.tip_to_reference[2][3]];
        assert!(p.iter().all(|v| v.is_finite()) && (p[2] - 100.0).abs() < 20.0, "{p:?} at {}", o.t_ns);
    }
    assert!(s.outputs.last().unwrap().t_ns > s.outputs.first().unwrap().t_ns);
}

#[test]
fn a_burst_of_ten_thousand_messages_in_ten_ms() {
    let dir = temp_dir("fault-burst");
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.record = Some(dir.join("r.ttrec").display().to_string());
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut client = TestClient::connect(service.listen_addr(), true);
    let mut up = plus.accept(Duration::from_secs(3));
    std::thread::sleep(Duration::from_millis(100));
    let t = utc_ns() - 10_000_000;
    let burst: Vec<u8> = (0..10_000).flat_map(|k| transform(TOOLS[k % 2], t + k as i64 * 1000, circle(t))).collect();
    up.write_all(&burst).unwrap();
    let after = stream_frames(&mut up, 100, Duration::from_micros(500));
    wait_until(Duration::from_secs(10), "burst processed", || service.frames_processed() == 10_000 + after as u64);
    let _ = client.collect(Duration::from_millis(300), |_| false);
    let s = stop(service);
    assert_eq!(s.frames, 10_100);
    assert_eq!(recorded_frames(&dir.join("r.ttrec")), 10_100, "every message of the burst is recorded");
    let valid: u64 = s.sensors.iter().map(|x| x.counters.valid).sum();
    assert_eq!(valid, 10_100);
    let c = &s.clients.connected.iter().chain(&s.clients.finished).next().unwrap();
    // The client's queue (256) overflowed during the burst or not: either way every message is
    // either sent or counted as dropped.
    assert!(c.sent + c.dropped >= 2 * s.outputs_sent, "{c:?} vs {} outputs", s.outputs_sent);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn nan_infinite_and_non_rigid_matrices_are_refused() {
    let plus = FakePlus::bind();
    let config = fake_config(&plus.addr());
    let service = spawn(config, ServeOptions { keep_outputs: true, ..Default::default() }).unwrap();
    let mut up = plus.accept(Duration::from_secs(3));
    let bad: Vec<[[f64; 4]; 4]> = {
        let base = circle(0);
        let mut nan = base;
        nan[0][3] = f64::NAN;
        let mut inf = base;
        inf[1][1] = f64::INFINITY;
        let mut scaled = base;
        (0..3).for_each(|i| scaled[i][i] = 2.0);
        let mut sheared = base;
        sheared[0][1] = 0.5;
        let mut mirrored = base;
        mirrored[2][2] = -1.0;
        vec![nan, inf, scaled, sheared, mirrored]
    };
    let mut sent = 0;
    for round in 0..20 {
        for k in 0..10 {
            let t = utc_ns();
            let m = if k == 4 && round % 2 == 0 { bad[round / 2 % bad.len()] } else { circle(t) };
            up.write_all(&transform(TOOLS[k % 2], t, m)).unwrap();
            sent += 1;
            std::thread::sleep(Duration::from_micros(500));
        }
    }
    wait_until(Duration::from_secs(3), "all frames processed", || service.frames_processed() == sent);
    let s = stop(service);
    assert_eq!(s.sensors[0].counters.malformed, 10, "{:?}", s.sensors[0].counters);
    assert_eq!(s.sensors[0].counters.valid, 90);
    assert_eq!(s.sensors[1].counters.malformed, 0);
    assert!(!s.outputs.is_empty());
    for o in &s.outputs {
        assert!(o.tip_to_reference.iter().flatten().all(|v| v.is_finite()));
        let p2 = o.tip_to_reference[2][3];
        assert!((p2 - 100.0).abs() < 20.0, "no scaled pose reached the output: z {p2}");
    }
}

#[test]
fn a_device_that_is_not_configured() {
    let plus = FakePlus::bind();
    let config = fake_config(&plus.addr());
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut client = TestClient::connect(service.listen_addr(), true);
    let mut up = plus.accept(Duration::from_secs(3));
    let mut sent = 0;
    for k in 0..300 {
        let t = utc_ns();
        let device = if k % 3 == 2 { "StylusToTrackr" } else { TOOLS[k % 2] };
        up.write_all(&transform(device, t, circle(t))).unwrap();
        sent += 1;
        std::thread::sleep(Duration::from_micros(300));
    }
    wait_until(Duration::from_secs(3), "all frames processed", || service.frames_processed() == sent);
    assert!(outputs(&mut client, 20, Duration::from_secs(3)) >= 20);
    let s = stop(service);
    let c = s.connections.values().next().unwrap();
    assert_eq!(c.unknown_device, 100);
    assert_eq!(c.unknown_devices.get("StylusToTrackr"), Some(&100));
    assert_eq!(s.sensors.iter().map(|x| x.counters.valid).sum::<u64>(), 200);
}

#[test]
fn a_message_larger_than_max_message_bytes() {
    let dir = temp_dir("fault-big");
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.max_message_bytes = 4096;
    config.record = Some(dir.join("r.ttrec").display().to_string());
    let service = spawn(config, ServeOptions::default()).unwrap();
    let mut up = plus.accept(Duration::from_secs(3));
    let first = stream_frames(&mut up, 30, Duration::from_micros(500));
    let big = Message::new("Notes", Content::String(StringMessage::text(&"x".repeat(10_000)))).unwrap().encode().unwrap();
    up.write_all(&big).unwrap();
    // That connection is closed; the service reconnects and goes on.
    let mut again = plus.accept(Duration::from_secs(3));
    let second = stream_frames(&mut again, 30, Duration::from_micros(500));
    wait_until(Duration::from_secs(3), "frames after reconnect", || service.frames_processed() == (first + second) as u64);
    // A client sending one is closed too; another client is unaffected.
    let mut good = TestClient::connect(service.listen_addr(), true);
    let mut hostile = TestClient::connect(service.listen_addr(), false);
    hostile.stream.write_all(&big).unwrap();
    assert!(hostile.closed_within(Duration::from_secs(2)));
    let more = stream_frames(&mut again, 40, Duration::from_micros(500));
    assert!(outputs(&mut good, 10, Duration::from_secs(3)) >= 10);
    wait_until(Duration::from_secs(3), "frames after the hostile client", || service.frames_processed() == (first + second + more) as u64);
    let s = stop(service);
    let c1 = s.connections.values().next().unwrap();
    assert!(c1.close_reason.as_deref().unwrap().contains("malformed input"), "{c1:?}");
    assert_eq!(s.connections.len(), 2);
    assert_eq!(s.clients.closed_malformed, 1);
    assert_eq!(recorded_frames(&dir.join("r.ttrec")), first + second + more, "the frames before it stay recorded");
    std::fs::remove_dir_all(&dir).unwrap();
}
