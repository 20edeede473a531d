//! Faults that need a process of their own (the `tiptrack-service` binary): the disk filling up
//! while recording (a file-size limit on the process: writes past it fail as on a full disk) and
//! SIGTERM during recording. SIGKILL: tests/crash.rs.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use common::{circle, fake_config, named, temp_dir, transform, utc_ns, FakePlus, TestClient};
use tiptrack_igtl::Content;
use tiptrack_service::record::{read_recording, Record};

/// Start the binary serving `config` for at most `duration` s, through `sh` with `limits`
/// (shell commands run before exec); returns it and the address it listens on.
fn start(config: &tiptrack_service::ServiceConfig, dir: &std::path::Path, limits: &str, duration: &str) -> (Child, std::net::SocketAddr, BufReader<std::process::ChildStdout>) {
    let cfg = dir.join("config.json");
    std::fs::write(&cfg, config.to_json()).unwrap();
    let script = format!("{limits} exec \"$0\" serve \"$1\" --duration {duration}");
    let mut child = Command::new("sh")
        .arg("-c")
        .arg(script)
        .arg(env!("CARGO_BIN_EXE_tiptrack-service"))
        .arg(&cfg)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    let addr = line.trim().strip_prefix("listening ").unwrap_or_else(|| panic!("{line:?}")).parse().unwrap();
    (child, addr, out)
}

fn summary(out: &mut BufReader<std::process::ChildStdout>) -> serde_json::Value {
    let mut line = String::new();
    out.read_line(&mut line).unwrap();
    serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:?}"))
}

fn feed(up: &mut std::net::TcpStream, n: usize) -> usize {
    use std::io::Write;
    for k in 0..n {
        let t = utc_ns();
        let tool = ["StylusToTracker", "EM1ToEmTracker"][k % 2];
        if up.write_all(&transform(tool, t, circle(t))).is_err() {
            return k;
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    n
}

#[test]
fn disk_full_while_recording_keeps_fusing_and_says_so() {
    let dir = temp_dir("fault-diskfull");
    let path = dir.join("r.ttrec");
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.record = Some(path.display().to_string());
    config.record_flush_ms = 10;
    config.status_rate_hz = 10.0;
    // 64 blocks (32 or 64 KiB, by the shell): full after a few hundred frames. SIGXFSZ ignored, so
    // the write fails with EFBIG the way it fails with ENOSPC on a full disk.
    let (mut child, addr, mut out) = start(&config, &dir, "ulimit -f 64; trap '' XFSZ;", "20");
    let mut client = TestClient::connect(addr, true);
    let mut up = plus.accept(Duration::from_secs(5));
    let sent = feed(&mut up, 3000);
    // After the recording stopped: outputs still come, and the status says why it stopped.
    let msgs = client.collect(Duration::from_secs(3), |m| {
        named(m, "TipTrackStatus").any(|s| matches!(&s.content, Content::String(x) if x.as_str().unwrap().contains("\"recording\":\"stopped")))
    });
    let status = named(&msgs, "TipTrackStatus").last().expect("service status");
    let Content::String(text) = &status.content else { panic!() };
    assert!(text.as_str().unwrap().contains("\"recording\":\"stopped: recording"), "{:?}", text.as_str());
    let more = feed(&mut up, 200);
    let after = client.collect(Duration::from_secs(3), |m| named(m, "TipToReference").count() >= 50);
    assert!(named(&after, "TipToReference").count() >= 50, "fusing goes on after the disk is full");
    let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
    let s = summary(&mut out);
    assert!(child.wait().unwrap().success());
    let rec = &s["record"];
    eprintln!("record: {rec}");
    assert!(rec["error"].as_str().unwrap().contains("too large") || rec["error"].as_str().unwrap().contains("space"), "{rec}");
    assert_eq!(s["frames"].as_u64().unwrap(), (sent + more) as u64, "every frame was processed");
    // What reached the file reads back: a prefix of the session, a torn tail at worst.
    let file = read_recording(&path).unwrap();
    let frames = file.records.iter().filter(|r| matches!(r, Record::Frame { .. })).count();
    assert!(frames > 50 && frames < sent, "{frames} of {sent} frames in the file");
    assert!(std::fs::metadata(&path).unwrap().len() <= 64 * 1024);
    assert!(matches!(file.records[0], Record::Session { .. }));
    let replay = tiptrack_service::replay_file(&path).unwrap();
    assert!(!replay.clean_end && replay.frames as usize == frames);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn sigterm_during_recording_ends_the_file_cleanly() {
    let dir = temp_dir("fault-sigterm");
    let path = dir.join("r.ttrec");
    let plus = FakePlus::bind();
    let mut config = fake_config(&plus.addr());
    config.record = Some(path.display().to_string());
    let (mut child, _addr, mut out) = start(&config, &dir, "", "20");
    let mut up = plus.accept(Duration::from_secs(5));
    let sent = feed(&mut up, 1000);
    // Let the service read what is in flight, then terminate it as `kill` / systemd would.
    std::thread::sleep(Duration::from_millis(200));
    let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
    let s = summary(&mut out);
    assert!(child.wait().unwrap().success(), "SIGTERM is a clean stop");
    let file = read_recording(&path).unwrap();
    assert_eq!(file.torn_tail, None);
    assert!(matches!(file.records.last(), Some(Record::End { .. })), "the end record is written");
    let frames = file.records.iter().filter(|r| matches!(r, Record::Frame { .. })).count();
    assert_eq!(frames, sent, "every frame sent is in the file");
    let replay = tiptrack_service::replay_file(&path).unwrap();
    assert!(replay.clean_end);
    assert_eq!(replay.outputs_digest, s["outputs_digest"].as_str().unwrap(), "replay is bit-exact");
    std::fs::remove_dir_all(&dir).unwrap();
}
