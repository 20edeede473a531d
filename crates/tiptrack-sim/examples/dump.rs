//! Print a built-in scenario with every default resolved, its recording, or the recording's
//! first lines: `cargo run -p tiptrack-sim --example dump -- <scenario> [toml|jsonl|head] [seed]`.

use tiptrack_sim::{simulate, Scenario};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("nominal", String::as_str);
    let s = Scenario::builtin(name).expect("a built-in scenario");
    let seed: u64 = args.get(3).and_then(|v| v.parse().ok()).unwrap_or(1);
    match args.get(2).map_or("toml", String::as_str) {
        "jsonl" => {
            let stdout = std::io::stdout();
            let mut out = std::io::BufWriter::new(stdout.lock());
            simulate(&s, seed).write_jsonl(&mut out).expect("writing to stdout");
        }
        "head" => {
            let mut out = Vec::new();
            simulate(&s, seed).write_jsonl(&mut out).expect("writing to memory");
            let text = String::from_utf8(out).expect("JSON is UTF-8");
            for line in text.lines().take(12) {
                println!("{line}");
            }
        }
        _ => print!("{}", s.to_toml_string()),
    }
}
