//! Minimal logging to stderr: connection events and rejections are rare and must be visible to
//! the person at the console; a logging framework would be one more thing to configure.

#[derive(Debug, Clone, Copy)]
pub struct Log {
    pub enabled: bool,
}

impl Log {
    pub fn info(&self, msg: &str) {
        if self.enabled {
            eprintln!("tiptrack serve: {msg}");
        }
    }

    pub fn warn(&self, msg: &str) {
        if self.enabled {
            eprintln!("tiptrack serve: warning: {msg}");
        }
    }
}
