//! Errors of the simulator: bad scenarios (named by key) and unreadable recordings.

use std::fmt;

/// One problem found in a scenario, named by its dotted key path
/// (e.g. `sensors.optical.rate_hz = -60: must be > 0`).
#[derive(Debug, Clone, PartialEq)]
pub struct Problem {
    pub key: String,
    pub value: String,
    pub problem: String,
}

impl fmt::Display for Problem {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} = {}: {}", self.key, self.value, self.problem)
    }
}

/// Every problem of a scenario, one per line, so that a user fixes them all in one pass.
#[derive(Debug, Clone, PartialEq)]
pub struct Problems(pub Vec<Problem>);

impl fmt::Display for Problems {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        for (i, p) in self.0.iter().enumerate() {
            if i > 0 {
                writeln!(f)?;
            }
            write!(f, "{p}")?;
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// The TOML did not parse or did not fit the schema (unknown key, wrong type). The message
    /// from the TOML parser names the key and the line.
    #[error("scenario: {0}")]
    Toml(String),
    /// The scenario parsed but is impossible (negative rate, latency longer than the run, ...).
    #[error("invalid scenario:\n{0}")]
    Invalid(Problems),
    #[error("unknown built-in scenario {name:?}; known: {known}")]
    UnknownScenario { name: String, known: String },
    #[error("recording line {line}: {message}")]
    Recording { line: usize, message: String },
    #[error("recording: {0}")]
    Io(#[from] std::io::Error),
}

impl SimError {
    /// The problems of an `Invalid` error (empty for the other kinds), for tests and tools.
    pub fn problems(&self) -> &[Problem] {
        match self {
            SimError::Invalid(p) => &p.0,
            _ => &[],
        }
    }
}
