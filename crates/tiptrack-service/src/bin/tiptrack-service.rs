//! Stand-alone service binary, for tests that must kill a real process (crash safety of the
//! recording) and for running without Python. Users normally type `tiptrack serve` instead.
//!
//! ```text
//! tiptrack-service serve CONFIG.json [--duration S] [--pipeline METHOD]
//! tiptrack-service standin SCENARIO [--listen HOST:PORT] [--seed N] [--fast] [--truth]
//! tiptrack-service soak [--minutes M] [--tool-hz HZ|real] [--record PATH] [--json OUT]
//! ```
//! `soak` is `tiptrack soak`'s engine without Python (rows on stderr, the report as JSON).
//! Both print one line `listening HOST:PORT` on stdout once bound.

use std::io::Write;
use std::time::Duration;

use tiptrack_service::{by_name, configured, spawn, spawn_standin, ServeOptions, ServiceConfig, StandInOptions};

fn usage() -> ! {
    eprintln!("usage: tiptrack-service serve CONFIG.json [--duration S] [--pipeline METHOD]\n       tiptrack-service standin SCENARIO [--listen HOST:PORT] [--seed N] [--fast] [--truth]");
    std::process::exit(2)
}

fn flag(args: &[String], name: &str) -> Option<String> {
    args.iter().position(|a| a == name).map(|i| args.get(i + 1).cloned().unwrap_or_else(|| usage()))
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let result = match args.first().map(String::as_str) {
        Some("serve") => serve(&args[1..]),
        Some("standin") => standin(&args[1..]),
        Some("soak") => soak(&args[1..]),
        _ => usage(),
    };
    if let Err(e) = result {
        eprintln!("tiptrack-service: {e}");
        std::process::exit(1);
    }
}

fn announce(addr: std::net::SocketAddr) {
    println!("listening {addr}");
    let _ = std::io::stdout().flush();
}

fn serve(args: &[String]) -> Result<(), Box<dyn std::error::Error>> {
    let path = args.first().unwrap_or_else(|| usage());
    let config = ServiceConfig::from_json(&std::fs::read_to_string(path)?)?;
    let duration = flag(args, "--duration").map(|s| s.parse::<f64>().map(Duration::from_secs_f64)).transpose()?;
    // Without --pipeline, the configuration's method (or the default for its sensors).
    let pipeline = match flag(args, "--pipeline") {
        Some(name) => by_name(&name, &config)?,
        None => configured(&config)?,
    };
    let h = spawn(config, ServeOptions { duration, pipeline: Some(pipeline), ..Default::default() })?;
    announce(h.listen_addr());
    until_signal(&h)?;
    let summary = h.join()?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}

/// SIGTERM (`kill`, systemd, `docker stop`) and SIGINT end the run as its duration would: the
/// recording gets its end record, the summary is printed. (SIGKILL cannot be caught: the file then
/// holds what was flushed, see record.rs.)
fn until_signal(h: &tiptrack_service::ServiceHandle) -> std::io::Result<()> {
    use tokio::signal::unix::{signal, SignalKind};
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    rt.block_on(async {
        let mut term = signal(SignalKind::terminate())?;
        let mut int = signal(SignalKind::interrupt())?;
        while !h.is_finished() {
            tokio::select! {
                _ = term.recv() => break,
                _ = int.recv() => break,
                _ = tokio::time::sleep(Duration::from_millis(50)) => {}
            }
        }
        h.stop();
        Ok(())
    })
}

fn standin(args: &[String]) -> Result<(), Box<dyn std::error::Error>> {
    let name = args.first().unwrap_or_else(|| usage());
    let seed = flag(args, "--seed").map(|s| s.parse::<u64>()).transpose()?.unwrap_or(1);
    let rec = tiptrack_sim::simulate(&tiptrack_sim::Scenario::builtin(name)?, seed);
    let mut o = StandInOptions {
        realtime: !args.iter().any(|a| a == "--fast"),
        truth: args.iter().any(|a| a == "--truth"),
        ..Default::default()
    };
    if let Some(l) = flag(args, "--listen") {
        o.listen = l;
    }
    let h = spawn_standin(&rec, o)?;
    announce(h.local_addr());
    h.join()?;
    Ok(())
}

fn soak(args: &[String]) -> Result<(), Box<dyn std::error::Error>> {
    let mut o = tiptrack_service::soak::SoakOptions::default();
    if let Some(m) = flag(args, "--minutes") {
        o.minutes = m.parse()?;
        o.warmup_s = o.warmup_s.min(o.minutes * 60.0 / 4.0);
    }
    if let Some(r) = flag(args, "--tool-hz") {
        o.rate_hz = if r == "real" { None } else { Some(r.parse()?) };
    }
    if let Some(p) = flag(args, "--record") {
        o.record = p.into();
    }
    let report = tiptrack_service::soak::soak(&o, &mut |row| {
        eprintln!("{}", row.to_json());
        true
    })?;
    let json = report.to_json();
    match flag(args, "--json") {
        Some(p) => std::fs::write(p, &json)?,
        None => println!("{json}"),
    }
    Ok(())
}
