//! The recording: a crash-safe, append-only log of everything the engine saw, in the order it
//! saw it.
//!
//! File layout (all integers little-endian):
//! - magic `TIPTRACKSVC\0` (12 bytes), format version u32 = 1;
//! - records: `len u32` (of kind + payload), `kind u8`, payload, `crc64 u64` of kind + payload
//!   (CRC-64/ECMA-182, the OpenIGTLink CRC).
//!
//! Kinds: 0 session (JSON: configuration, pipeline, start time), 1 frame (conn u32, arrival
//! i64 ns, the message's raw bytes exactly as received), 2 tick (t i64 ns), 3 connect (conn u32,
//! t i64, peer UTF-8), 4 disconnect (conn u32, t i64, reason UTF-8), 5 end (t i64).
//!
//! Crash safety: records are appended through a buffer that is handed to the OS at least every
//! `flush_interval` (default 50 ms), so a SIGKILL loses at most the records of the last
//! interval; the kernel keeps what was written even though the process died. (A power cut can
//! lose more: the file is not fsynced on every flush.) After a crash the file ends in a partial
//! record at worst: the reader detects it by its length running past the end of the file and
//! reports it as a torn tail, not as an error. A complete record whose CRC fails is corruption
//! and is an error.

use std::fs::File;
use std::io::{BufWriter, Read, Write};
use std::path::Path;
use std::time::{Duration, Instant};

use tiptrack_igtl::crc64;

use crate::error::ServiceError;

pub const MAGIC: &[u8; 12] = b"TIPTRACKSVC\0";
pub const FORMAT_VERSION: u32 = 1;
/// Longer than any message we accept (max_message_bytes is checked at 58 bytes); a length above
/// this is taken for a corrupted length field.
pub const MAX_RECORD: u32 = 1 << 30;

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Record {
    Session { json: String },
    Frame { conn: u32, arrival_ns: i64, raw: Vec<u8> },
    Tick { t_ns: i64 },
    Connect { conn: u32, t_ns: i64, peer: String },
    Disconnect { conn: u32, t_ns: i64, reason: String },
    End { t_ns: i64 },
}

impl Record {
    fn encode_into(&self, out: &mut Vec<u8>) {
        let start = out.len();
        out.extend_from_slice(&[0; 4]);
        let body_at = out.len();
        match self {
            Record::Session { json } => {
                out.push(0);
                out.extend_from_slice(json.as_bytes());
            }
            Record::Frame { conn, arrival_ns, raw } => {
                out.push(1);
                out.extend_from_slice(&conn.to_le_bytes());
                out.extend_from_slice(&arrival_ns.to_le_bytes());
                out.extend_from_slice(raw);
            }
            Record::Tick { t_ns } => {
                out.push(2);
                out.extend_from_slice(&t_ns.to_le_bytes());
            }
            Record::Connect { conn, t_ns, peer } => {
                out.push(3);
                out.extend_from_slice(&conn.to_le_bytes());
                out.extend_from_slice(&t_ns.to_le_bytes());
                out.extend_from_slice(peer.as_bytes());
            }
            Record::Disconnect { conn, t_ns, reason } => {
                out.push(4);
                out.extend_from_slice(&conn.to_le_bytes());
                out.extend_from_slice(&t_ns.to_le_bytes());
                out.extend_from_slice(reason.as_bytes());
            }
            Record::End { t_ns } => {
                out.push(5);
                out.extend_from_slice(&t_ns.to_le_bytes());
            }
        }
        let len = (out.len() - body_at) as u32;
        out[start..body_at].copy_from_slice(&len.to_le_bytes());
        let crc = crc64(&out[body_at..]);
        out.extend_from_slice(&crc.to_le_bytes());
    }

    fn decode(body: &[u8]) -> Result<Record, String> {
        let (&kind, p) = body.split_first().ok_or("empty record")?;
        let u32_at =
            |b: &[u8], at: usize| b.get(at..at + 4).map(|s| u32::from_le_bytes(s.try_into().expect("4 bytes")));
        let i64_at =
            |b: &[u8], at: usize| b.get(at..at + 8).map(|s| i64::from_le_bytes(s.try_into().expect("8 bytes")));
        let short = || format!("record of kind {kind} is too short ({} bytes)", p.len());
        let text =
            |b: &[u8]| String::from_utf8(b.to_vec()).map_err(|_| format!("record of kind {kind}: text is not UTF-8"));
        Ok(match kind {
            0 => Record::Session { json: text(p)? },
            1 => Record::Frame {
                conn: u32_at(p, 0).ok_or_else(short)?,
                arrival_ns: i64_at(p, 4).ok_or_else(short)?,
                raw: p[12..].to_vec(),
            },
            2 => Record::Tick { t_ns: i64_at(p, 0).ok_or_else(short)? },
            3 | 4 => {
                let conn = u32_at(p, 0).ok_or_else(short)?;
                let t_ns = i64_at(p, 4).ok_or_else(short)?;
                let s = text(&p[12..])?;
                if kind == 3 {
                    Record::Connect { conn, t_ns, peer: s }
                } else {
                    Record::Disconnect { conn, t_ns, reason: s }
                }
            }
            5 => Record::End { t_ns: i64_at(p, 0).ok_or_else(short)? },
            k => return Err(format!("unknown record kind {k}")),
        })
    }
}

/// Appends records; flushes to the OS every `flush_interval`.
pub struct RecordWriter {
    out: BufWriter<File>,
    path: String,
    scratch: Vec<u8>,
    flush_interval: Duration,
    last_flush: Instant,
    dirty: bool,
    pub records: u64,
    pub bytes: u64,
}

impl RecordWriter {
    pub fn create(path: &Path, flush_interval: Duration) -> Result<Self, ServiceError> {
        let p = path.display().to_string();
        let io = |source| ServiceError::RecordIo { path: p.clone(), source };
        let file = File::create(path).map_err(io)?;
        let mut out = BufWriter::with_capacity(1 << 16, file);
        out.write_all(MAGIC).map_err(io)?;
        out.write_all(&FORMAT_VERSION.to_le_bytes()).map_err(io)?;
        out.flush().map_err(io)?;
        Ok(RecordWriter {
            out,
            path: p.clone(),
            scratch: Vec::new(),
            flush_interval,
            last_flush: Instant::now(),
            dirty: false,
            records: 0,
            bytes: 16,
        })
    }

    pub fn append(&mut self, r: &Record) -> Result<(), ServiceError> {
        self.scratch.clear();
        r.encode_into(&mut self.scratch);
        self.out
            .write_all(&self.scratch)
            .map_err(|source| ServiceError::RecordIo { path: self.path.clone(), source })?;
        self.records += 1;
        self.bytes += self.scratch.len() as u64;
        self.dirty = true;
        Ok(())
    }

    /// When the next flush is due, if anything is waiting.
    pub fn flush_deadline(&self) -> Option<Instant> {
        self.dirty.then(|| self.last_flush + self.flush_interval)
    }

    /// Flush if the interval has passed (cheap to call after every record).
    pub fn maybe_flush(&mut self, now: Instant) -> Result<(), ServiceError> {
        if self.dirty && now >= self.last_flush + self.flush_interval {
            self.flush()?;
        }
        Ok(())
    }

    pub fn flush(&mut self) -> Result<(), ServiceError> {
        self.out.flush().map_err(|source| ServiceError::RecordIo { path: self.path.clone(), source })?;
        self.last_flush = Instant::now();
        self.dirty = false;
        Ok(())
    }
}

impl Drop for RecordWriter {
    fn drop(&mut self) {
        let _ = self.out.flush();
    }
}

/// The incomplete last record of a file cut short by a crash.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TornTail {
    /// Where the incomplete record starts.
    pub offset: u64,
    /// Bytes of it that reached the file.
    pub bytes: u64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct ReadRecording {
    pub records: Vec<Record>,
    pub torn_tail: Option<TornTail>,
}

/// Read a whole recording. A partial last record is reported in `torn_tail`; anything else that
/// does not parse is an error naming the byte offset.
pub fn read_recording(path: &Path) -> Result<ReadRecording, ServiceError> {
    let mut records = Vec::new();
    let torn_tail = for_each_record(path, |r| records.push(r))?;
    Ok(ReadRecording { records, torn_tail })
}

/// Stream a recording record by record (memory: one record, whatever the file's size); returns
/// the torn tail if the file ends in one. Errors as `read_recording`.
pub fn for_each_record(path: &Path, mut each: impl FnMut(Record)) -> Result<Option<TornTail>, ServiceError> {
    let p = path.display().to_string();
    let io = |source| ServiceError::RecordIo { path: p.clone(), source };
    let file = File::open(path).map_err(io)?;
    let mut r = std::io::BufReader::with_capacity(1 << 16, file);
    let mut head = Vec::with_capacity(16);
    (&mut r).take(16).read_to_end(&mut head).map_err(io)?;
    let format = |(offset, message)| ServiceError::RecordFormat { path: p.clone(), offset, message };
    check_file_header(&head).map_err(format)?;
    let mut at = 16u64;
    let mut buf = Vec::new();
    loop {
        buf.clear();
        // Length first: a length that cannot be is corruption, not a reason to read 4 GiB.
        (&mut r).take(4).read_to_end(&mut buf).map_err(io)?;
        if buf.is_empty() {
            return Ok(None);
        }
        let want = match record_len(&buf) {
            Some(len) => {
                check_len(len).map_err(|m| format((at, m)))?;
                4 + len as usize + 8
            }
            None => 4,
        };
        (&mut r).take((want - buf.len()) as u64).read_to_end(&mut buf).map_err(io)?;
        match parse_one(&buf).map_err(|m| format((at, m)))? {
            Some((rec, n)) => {
                each(rec);
                at += n as u64;
            }
            None => return Ok(Some(TornTail { offset: at, bytes: buf.len() as u64 })),
        }
    }
}

fn check_file_header(data: &[u8]) -> Result<(), (u64, String)> {
    if data.len() < 16 {
        return Err((0, format!("{} bytes: too short for the 16-byte file header", data.len())));
    }
    if &data[..12] != MAGIC {
        return Err((0, "not a tiptrack service recording (bad magic)".into()));
    }
    let version = u32::from_le_bytes(data[12..16].try_into().expect("4 bytes"));
    if version != FORMAT_VERSION {
        return Err((12, format!("format version {version}, this reader knows {FORMAT_VERSION}")));
    }
    Ok(())
}

fn record_len(rest: &[u8]) -> Option<u32> {
    rest.first_chunk::<4>().map(|b| u32::from_le_bytes(*b))
}

fn check_len(len: u32) -> Result<(), String> {
    if len == 0 || len > MAX_RECORD {
        return Err(format!("record length {len} is impossible"));
    }
    Ok(())
}

/// The record at the start of `rest` and its size on disk; `None` if `rest` ends inside it
/// (a torn tail).
fn parse_one(rest: &[u8]) -> Result<Option<(Record, usize)>, String> {
    let Some(len) = record_len(rest) else { return Ok(None) };
    check_len(len)?;
    let total = 4 + len as usize + 8;
    if rest.len() < total {
        return Ok(None);
    }
    let body = &rest[4..4 + len as usize];
    let crc = u64::from_le_bytes(rest[4 + len as usize..total].try_into().expect("8 bytes"));
    if crc64(body) != crc {
        return Err("record CRC mismatch (corrupted, not a torn tail)".into());
    }
    Ok(Some((Record::decode(body)?, total)))
}

/// A recording held in memory (`read_recording` streams the file through the same parser).
pub fn parse_recording(data: &[u8]) -> Result<ReadRecording, (u64, String)> {
    check_file_header(data)?;
    let mut at = 16usize;
    let mut records = Vec::new();
    while at < data.len() {
        match parse_one(&data[at..]).map_err(|m| (at as u64, m))? {
            Some((r, n)) => {
                records.push(r);
                at += n;
            }
            None => return Ok(ReadRecording { records, torn_tail: Some(TornTail { offset: at as u64, bytes: (data.len() - at) as u64 }) }),
        }
    }
    Ok(ReadRecording { records, torn_tail: None })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<Record> {
        vec![
            Record::Session { json: "{}".into() },
            Record::Connect { conn: 1, t_ns: 5, peer: "127.0.0.1:18944".into() },
            Record::Frame { conn: 1, arrival_ns: -7, raw: vec![1, 2, 3, 0, 255] },
            Record::Tick { t_ns: i64::MAX },
            Record::Disconnect { conn: 1, t_ns: 9, reason: "eof".into() },
            Record::End { t_ns: 10 },
        ]
    }

    #[test]
    fn round_trip_and_every_torn_length() {
        let dir = std::env::temp_dir().join(format!("tiptrack-rec-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.ttrec");
        {
            let mut w = RecordWriter::create(&path, Duration::from_millis(50)).unwrap();
            for r in sample() {
                w.append(&r).unwrap();
            }
        }
        let data = std::fs::read(&path).unwrap();
        let full = parse_recording(&data).unwrap();
        assert_eq!(full.records, sample());
        assert_eq!(full.torn_tail, None);
        // Cut the file at every length: always a prefix of the records, the rest a torn tail.
        let ends: Vec<usize> = {
            let mut v = vec![16];
            let mut at = 16;
            while at < data.len() {
                at += 4 + u32::from_le_bytes(data[at..at + 4].try_into().unwrap()) as usize + 8;
                v.push(at);
            }
            v
        };
        for cut in 16..data.len() {
            let r = parse_recording(&data[..cut]).unwrap();
            let complete = ends.iter().filter(|&&e| e <= cut).count() - 1;
            assert_eq!(r.records, sample()[..complete].to_vec(), "cut {cut}");
            assert_eq!(r.torn_tail.is_some(), !ends.contains(&cut), "cut {cut}");
        }
        let mut bad = data.clone();
        bad[30] ^= 1;
        assert!(parse_recording(&bad).unwrap_err().1.contains("CRC"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
