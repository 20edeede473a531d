//! Crash safety of the recording: a real `tiptrack-service` process is killed with SIGKILL
//! while recording; everything older than the flush interval must be in the file, and the file
//! must read back (a torn tail skipped, not an error) and replay.

mod common;

use std::collections::HashSet;
use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use common::{short_recording, temp_dir};
use tiptrack_service::record::{read_recording, Record};
use tiptrack_service::{config_for_recording, replay_file, spawn_standin, StandInOptions};

#[test]
fn sigkill_loses_at_most_the_flush_interval() {
    let rec = short_recording(3.0, 5);
    let standin = spawn_standin(
        &rec,
        StandInOptions { listen: "127.0.0.1:0".into(), realtime: true, log: false, ..Default::default() },
    )
    .unwrap();
    let dir = temp_dir("crash");
    let record = dir.join("killed.ttrec");
    let mut config = config_for_recording(&rec, &standin.local_addr().to_string());
    config.listen = "127.0.0.1:0".into();
    config.record = Some(record.display().to_string());
    config.record_flush_ms = 50;
    config.log = false;
    let cfg_path = dir.join("config.json");
    std::fs::write(&cfg_path, config.to_json()).unwrap();

    let mut child = Command::new(env!("CARGO_BIN_EXE_tiptrack-service"))
        .arg("serve")
        .arg(&cfg_path)
        .arg("--duration")
        .arg("20")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let mut line = String::new();
    BufReader::new(child.stdout.take().unwrap()).read_line(&mut line).unwrap();
    assert!(line.starts_with("listening "), "{line:?}");
    std::thread::sleep(Duration::from_millis(1200));
    let kill_utc = SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as i64;
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    standin.stop();
    let epoch = standin.join().unwrap().epoch_ns.unwrap();

    let file = read_recording(&record).unwrap();
    assert!(matches!(file.records.first(), Some(Record::Session { .. })));
    assert!(!file.records.iter().any(|r| matches!(r, Record::End { .. })), "killed: no end record");
    let got: HashSet<(Vec<u8>, u64)> = file
        .records
        .iter()
        .filter_map(|r| match r {
            Record::Frame { raw, .. } => {
                let name = raw[14..34].iter().copied().take_while(|&b| b != 0).collect::<Vec<u8>>();
                Some((name, u64::from_be_bytes(raw[34..42].try_into().unwrap())))
            }
            _ => None,
        })
        .collect();
    // Sent more than flush interval + scheduling slack before the kill ⇒ recorded.
    let cutoff = kill_utc - epoch - 150_000_000;
    let mut expected = 0;
    for s in rec.samples.iter().filter(|s| s.t_arrival_ns <= cutoff && s.device.contains("To")) {
        let name = s.device.as_bytes()[..s.device.len().min(20)].to_vec();
        let ts = tiptrack_igtl::Timestamp::from_nanos(epoch + s.t_sensor_ns).unwrap().0;
        assert!(got.contains(&(name, ts)), "{} at {} ns missing", s.device, s.t_arrival_ns);
        expected += 1;
    }
    assert!(expected > 100, "only {expected} samples before the cutoff");
    eprintln!("{expected} samples sent before kill − 150 ms, all recorded; {} frames in the file", got.len());

    // A torn tail (half a record, as a crash mid-write leaves) is skipped and reported.
    let mut f = std::fs::OpenOptions::new().append(true).open(&record).unwrap();
    f.write_all(&[200, 0, 0, 0, 1, 2, 3]).unwrap();
    drop(f);
    let torn = read_recording(&record).unwrap();
    assert_eq!(torn.records, file.records);
    assert_eq!(torn.torn_tail.unwrap().bytes, 7);
    let re = replay_file(&record).unwrap();
    assert!(!re.clean_end && re.torn_tail.is_some() && !re.outputs.is_empty());
    assert_eq!(re.recorded_pipeline, tiptrack_service::TIPTRACK_NAME, "the binary serves tiptrack by default (an em and an optical sensor)");
    std::fs::remove_dir_all(&dir).unwrap();
}
