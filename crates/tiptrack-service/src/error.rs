//! Errors of the service. Transport problems of one peer (a bad frame, a slow client) are not
//! errors of the service: they are counted, logged and cost only that connection. What remains
//! here stops a run or a replay, and names the file, address or field involved.

use std::io;
use thiserror::Error;
use tiptrack_igtl::EncodeError;

#[derive(Debug, Error)]
pub enum ServiceError {
    /// A configuration value is missing, impossible or inconsistent; `field` names it.
    #[error("configuration: {field}: {message}")]
    Config { field: String, message: String },
    #[error("configuration JSON: {0}")]
    ConfigJson(#[from] serde_json::Error),
    /// A `tiptrack.toml` that does not parse or has an unknown key / a value of the wrong shape:
    /// the file, line, column and key are in the message.
    #[error("{0}")]
    ConfigToml(String),
    #[error("cannot resolve or bind {addr}: {source}")]
    Bind { addr: String, source: io::Error },
    /// A `connect` address that does not resolve (a typo in the host, or no port).
    #[error("connect {addr}: cannot resolve it ({source}); give HOST:PORT, e.g. 127.0.0.1:18944")]
    Resolve { addr: String, source: io::Error },
    #[error("cannot start the runtime: {0}")]
    Runtime(io::Error),
    #[error("recording {path}: {source}")]
    RecordIo { path: String, source: io::Error },
    /// The file is not a tiptrack service recording, or a complete record fails its CRC (a torn
    /// tail is not an error: it is reported in the replay result).
    #[error("recording {path}: {message} (at byte {offset})")]
    RecordFormat { path: String, offset: u64, message: String },
    #[error("cannot encode {what}: {source}")]
    Encode { what: String, source: EncodeError },
    /// An unknown built-in scenario (the message lists the known ones).
    #[error("scenario: {0}")]
    Scenario(String),
    /// The service thread panicked; the panic message is kept.
    #[error("service thread failed: {0}")]
    Thread(String),
}

impl ServiceError {
    pub(crate) fn config(field: impl Into<String>, message: impl Into<String>) -> Self {
        ServiceError::Config { field: field.into(), message: message.into() }
    }
}
