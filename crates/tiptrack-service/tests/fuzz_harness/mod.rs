//! Fuzz harness for the service's inputs other than the wire (that one is tiptrack-igtl's):
//! recordings (torn, corrupted, truncated), `tiptrack.toml` configurations and scenario files.
//! Used by `tests/fuzz_inputs.rs` (a smoke run in the test suite) and by
//! `examples/fuzz_inputs.rs` (≥ 100 k inputs per kind). Deterministic: a seed fixes every input.
//! The property: any input gives a value or a specific error, never a panic; each input's time is
//! measured (a hang shows as the slowest input).
#![allow(dead_code)]

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::time::{Duration, Instant};

use tiptrack_igtl::crc64;
use tiptrack_service::record::{parse_recording, read_recording, Record, RecordWriter, MAGIC};
use tiptrack_service::ServiceError;
use tiptrack_service::{SensorConfig, SensorKind, ServiceConfig};

/// splitmix64, as tiptrack-igtl's harness.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Recording,
    Config,
    Scenario,
}

impl Kind {
    pub fn parse(s: &str) -> Option<Kind> {
        match s {
            "recording" => Some(Kind::Recording),
            "config" => Some(Kind::Config),
            "scenario" => Some(Kind::Scenario),
            _ => None,
        }
    }
}

#[derive(Debug, Default, Clone)]
pub struct Stats {
    pub inputs: u64,
    pub ok: u64,
    pub errors: u64,
    /// Recordings: read with a torn tail.
    pub torn: u64,
    pub slowest: Duration,
}

/// A valid recording of every record kind (what `serve --record` writes), as bytes.
pub fn recording_corpus() -> Vec<u8> {
    // One file per call: the tests of a binary run on threads of one process, and one's
    // remove_file must not pull the corpus from under another's read (a CI run lost that race).
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let call = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let path = std::env::temp_dir().join(format!("tiptrack-fuzz-corpus-{}-{call}.ttrec", std::process::id()));
    {
        let mut w = RecordWriter::create(&path, Duration::from_millis(50)).unwrap();
        let frame = tiptrack_igtl::Message::new("StylusToTracker", tiptrack_igtl::Content::Transform(tiptrack_igtl::Transform::IDENTITY))
            .unwrap()
            .encode()
            .unwrap();
        let records = [
            Record::Session { json: r#"{"format":"tiptrack-service-recording","pipeline":"fused","started_ns":0,"config":{"sensors":[]}}"#.into() },
            Record::Connect { conn: 1, t_ns: 5, peer: "127.0.0.1:18944".into() },
            Record::Frame { conn: 1, arrival_ns: 7, raw: frame.clone() },
            Record::Tick { t_ns: 16_666_667 },
            Record::Frame { conn: 1, arrival_ns: 9, raw: frame },
            Record::Disconnect { conn: 1, t_ns: 9, reason: "peer closed".into() },
            Record::End { t_ns: 10 },
        ];
        for r in &records {
            w.append(r).unwrap();
        }
    }
    let data = std::fs::read(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    data
}

/// Valid configurations, as `tiptrack.toml` text.
pub fn config_corpus() -> Vec<String> {
    let mut optical = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
    optical.tip_offset_mm = [0.0, 0.0, -160.0];
    let mut em = SensorConfig::new("em2", "EM2ToEmTracker", SensorKind::Em);
    em.clock_via = Some("EM0ToEmTracker".into());
    em.clock_via_offset_mm = Some([0.0, 0.0, 100.0]);
    let mut a = ServiceConfig::with_sensors(vec![optical.clone(), em]);
    a.record = Some("run.ttrec".into());
    let b = ServiceConfig::with_sensors(vec![optical, SensorConfig::new("us", "TipToImage", SensorKind::Position)]);
    [a, b].iter().map(|c| toml::to_string(c).unwrap()).collect()
}

/// The built-in scenarios, as scenario `.toml` text.
pub fn scenario_corpus() -> Vec<String> {
    tiptrack_sim::Scenario::names().iter().map(|n| toml::to_string(&tiptrack_sim::Scenario::builtin(n).unwrap()).unwrap()).collect()
}

const NUMBERS: [&str; 16] =
    ["0", "-1", "1e309", "-1e309", "nan", "inf", "-inf", "18446744073709551616", "-9223372036854775809", "1e-320", "0.0", "4294967296", "\"\"", "[]", "{}", "true"];

/// Mutate TOML text: bytes and tokens (numbers swapped for edge values, lines dropped,
/// duplicated or swapped, keys renamed, strings made huge or odd).
pub fn mutate_text(rng: &mut Rng, text: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    for _ in 0..1 + rng.below(4) {
        if lines.is_empty() {
            break;
        }
        let i = rng.below(lines.len());
        match rng.below(8) {
            0 => {
                lines.remove(i);
            }
            1 => {
                let l = lines[i].clone();
                lines.insert(rng.below(lines.len()), l);
            }
            2 => {
                let j = rng.below(lines.len());
                lines.swap(i, j);
            }
            3 => {
                // A value replaced by an edge value.
                if let Some((k, _)) = lines[i].split_once(" = ") {
                    lines[i] = format!("{k} = {}", NUMBERS[rng.below(NUMBERS.len())]);
                }
            }
            4 => {
                if let Some((k, v)) = lines[i].split_once(" = ") {
                    lines[i] = format!("{k}x = {v}");
                }
            }
            5 => {
                if let Some((k, _)) = lines[i].split_once(" = ") {
                    let s = ["\u{0}", "Ä", "a".repeat(300).as_str(), "\\u0000", "é\u{200b}"][rng.below(5)].to_string();
                    lines[i] = format!("{k} = \"{}\"", s.replace('"', ""));
                }
            }
            6 => {
                let n = rng.below(lines[i].len() + 1);
                // On a char boundary: the text stays UTF-8, as a file read as text is.
                let n = (0..=n).rev().find(|&k| lines[i].is_char_boundary(k)).unwrap_or(0);
                lines[i].truncate(n)
            }
            _ => {
                let mut b = lines[i].clone().into_bytes();
                if !b.is_empty() {
                    let at = rng.below(b.len());
                    b[at] = [b'[', b']', b'"', b'=', b'\n', b'#', b'.', b'{', rng.next() as u8][rng.below(9)];
                }
                lines[i] = String::from_utf8_lossy(&b).into_owned();
            }
        }
    }
    lines.join("\n")
}

const INTERESTING: [u32; 8] = [0, 1, 8, 12, 13, 0xFFFF, 1 << 30, u32::MAX];

/// Mutate a recording: flips, overwrites, a record's length set to an edge value, cuts, inserts,
/// and half the time the CRCs recomputed, so that the record decoders see the mutated bodies.
pub fn mutate_recording(rng: &mut Rng, data: &[u8]) -> Vec<u8> {
    let mut b = data.to_vec();
    for _ in 0..1 + rng.below(4) {
        let at = rng.below(b.len());
        match rng.below(6) {
            0 => b[at] ^= 1 << rng.below(8),
            1 => b[at] = rng.next() as u8,
            2 => {
                let v = INTERESTING[rng.below(INTERESTING.len())].to_le_bytes();
                for (i, x) in v.iter().enumerate() {
                    if let Some(s) = b.get_mut(at + i) {
                        *s = *x;
                    }
                }
            }
            3 => b.truncate(at.max(if rng.chance(4) { 0 } else { 16 }).min(b.len())),
            4 => {
                let extra: Vec<u8> = (0..rng.below(24)).map(|_| rng.next() as u8).collect();
                b.splice(at..at, extra);
            }
            _ => {
                let end = (at + rng.below(24)).min(b.len());
                b.drain(at..end);
            }
        }
        if b.is_empty() {
            break;
        }
    }
    if rng.chance(2) {
        fix_crcs(&mut b);
    }
    b
}

/// Recompute each record's CRC where its length allows.
fn fix_crcs(b: &mut [u8]) {
    if b.len() < 16 || &b[..12] != MAGIC {
        return;
    }
    let mut at = 16;
    while at + 4 <= b.len() {
        let len = u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) as usize;
        let end = at + 4 + len + 8;
        if len == 0 || end > b.len() {
            return;
        }
        let crc = crc64(&b[at + 4..at + 4 + len]);
        b[at + 4 + len..end].copy_from_slice(&crc.to_le_bytes());
        at = end;
    }
}

/// One input of `kind`; panics with the input on a violation.
pub fn run_one(kind: Kind, rng: &mut Rng, corpus: &Corpus, stats: &mut Stats) {
    stats.inputs += 1;
    let t0 = Instant::now();
    match kind {
        Kind::Recording => {
            let input = if rng.chance(8) { (0..rng.below(64)).map(|_| rng.next() as u8).collect() } else { mutate_recording(rng, &corpus.recording) };
            let r = catch_unwind(AssertUnwindSafe(|| parse_recording(&input)));
            // Every 64th input also through the streaming reader (replay, soak): the same answer.
            if stats.inputs % 64 == 0 {
                let thread = format!("{:?}", std::thread::current().id()).replace(|c: char| !c.is_ascii_digit(), "");
                let path = std::env::temp_dir().join(format!("tiptrack-fuzz-{}-{thread}.ttrec", std::process::id()));
                std::fs::write(&path, &input).unwrap();
                let streamed = catch_unwind(AssertUnwindSafe(|| read_recording(&path)));
                let _ = std::fs::remove_file(&path);
                let same = match (&r, &streamed) {
                    (Ok(Ok(a)), Ok(Ok(b))) => a == b,
                    (Ok(Err((offset, _))), Ok(Err(ServiceError::RecordFormat { offset: o, .. }))) => offset == o,
                    _ => false,
                };
                assert!(same, "streaming and in-memory readers differ on {input:02x?}");
            }
            match r {
                Ok(Ok(read)) => {
                    stats.ok += 1;
                    stats.torn += u64::from(read.torn_tail.is_some());
                    // Every record is at least 13 bytes on disk: nothing is made up.
                    assert!(read.records.len() * 13 <= input.len(), "{} records from {} bytes", read.records.len(), input.len());
                }
                Ok(Err((offset, message))) => {
                    stats.errors += 1;
                    assert!(offset as usize <= input.len() && !message.is_empty());
                }
                Err(_) => panic!("recording reader panicked on {input:02x?}"),
            }
        }
        Kind::Config => {
            let base = &corpus.configs[rng.below(corpus.configs.len())];
            let text = mutate_text(rng, base);
            let r = catch_unwind(AssertUnwindSafe(|| {
                // A configuration that loads must also build the estimator it describes.
                ServiceConfig::from_toml(&text, "fuzz.toml").map(|c| tiptrack_service::configured(&c).map(|_| ()))
            }));
            match r {
                Ok(Ok(Ok(()))) => stats.ok += 1,
                Ok(Ok(Err(e))) | Ok(Err(e)) => {
                    stats.errors += 1;
                    assert!(!e.to_string().is_empty());
                }
                Err(_) => panic!("config loader panicked on:\n{text}"),
            }
        }
        Kind::Scenario => {
            let base = &corpus.scenarios[rng.below(corpus.scenarios.len())];
            let text = mutate_text(rng, base);
            match catch_unwind(AssertUnwindSafe(|| tiptrack_sim::Scenario::from_toml_str(&text))) {
                Ok(Ok(_)) => stats.ok += 1,
                Ok(Err(e)) => {
                    stats.errors += 1;
                    assert!(!e.to_string().is_empty());
                }
                Err(_) => panic!("scenario loader panicked on:\n{text}"),
            }
        }
    }
    stats.slowest = stats.slowest.max(t0.elapsed());
}

pub struct Corpus {
    pub recording: Vec<u8>,
    pub configs: Vec<String>,
    pub scenarios: Vec<String>,
}

impl Corpus {
    pub fn new() -> Corpus {
        Corpus { recording: recording_corpus(), configs: config_corpus(), scenarios: scenario_corpus() }
    }
}
