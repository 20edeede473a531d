//! Print a built-in scenario with every default resolved, or the first lines of its recording:
//! `cargo run -p tiptrack-sim --example dump -- <scenario> [toml|jsonl]`.

use tiptrack_sim::{simulate, Scenario};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let name = args.get(1).map_or("nominal", String::as_str);
    let s = Scenario::builtin(name).expect("a built-in scenario");
    match args.get(2).map_or("toml", String::as_str) {
        "jsonl" => {
            let mut out = Vec::new();
            simulate(&s, 1).write_jsonl(&mut out).expect("writing to memory");
            let text = String::from_utf8(out).expect("JSON is UTF-8");
            for line in text.lines().take(12) {
                println!("{line}");
            }
        }
        _ => print!("{}", s.to_toml_string()),
    }
}
