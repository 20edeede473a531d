//! `tiptrack soak` in small: seconds instead of an hour, the same accounting. Nothing sent is
//! missing from the recording, every client gets outputs, replay of the recording is bit-exact.

mod common;

use tiptrack_service::soak::{soak, SoakOptions};

#[test]
fn short_soak_loses_nothing_and_replays_bit_exact() {
    let dir = common::temp_dir("soak");
    let o = SoakOptions {
        minutes: 8.0 / 60.0,
        rate_hz: Some(200.0),
        clients: 2,
        record: dir.join("soak.ttrec"),
        segment_s: 3.0, // loops more than twice: the lap seams are crossed
        row_s: 2.0,
        rss_every_s: 1.0,
        warmup_s: 2.0,
        ..Default::default()
    };
    let mut seen = 0;
    let r = soak(&o, &mut |row| {
        seen += 1;
        row.row == seen
    })
    .unwrap();
    eprintln!("{}", r.to_json());
    assert_eq!(r.tools.len(), 4, "{:?}", r.tools);
    assert!(r.rows.len() >= 4, "{} rows", r.rows.len());
    assert!(r.sent > 4000, "sent {}", r.sent);
    assert_eq!((r.lost, r.in_flight_at_stop, r.frames_in, r.frames_recorded), (0, 0, r.sent, r.sent));
    assert!(r.replay_bit_exact, "replay {} outputs vs {} live", r.replay_outputs, r.outputs_sent);
    assert!(r.outputs_sent > 1000);
    assert!(r.outputs_received.iter().all(|&n| n > 1000), "{:?}", r.outputs_received);
    assert!(r.rows.iter().skip(1).all(|row| row.latency_p99_us.is_finite() && row.outputs_received > 0));
    assert_eq!(r.refused_transport, 0);
    assert!(r.recording_bytes > 100 * r.sent);
    std::fs::remove_dir_all(&dir).unwrap();
}
