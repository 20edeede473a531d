//! Where the tip error comes from: RMSE of each method split by the truth's phase — optical seen
//! and the tip straight (< 5°), seen and bent, occluded — over RUNS seeds from SEED:
//! `cargo run --release -p tiptrack-eval --example phases -- RUNS SEED SCENARIO...` (names or
//! .toml paths; the last row is the oracle, tiptrack given the true field), with the tip axis'
//! RMS error and the mean position NEES (3 when honest) per phase
//! (a diagnostic: reads the truth, as every evaluation does; the estimator never sees it).

use tiptrack_eval::methods::{run, Options};
use tiptrack_eval::metrics::{Scored, WARMUP_NS};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

const METHODS: [MethodName; 6] = [MethodName::EmRaw, MethodName::OpticalRigid, MethodName::Centralized, MethodName::Fused, MethodName::Patent, MethodName::Tiptrack];
const PHASES: [&str; 3] = ["straight", "bent", "occluded"];

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let runs: u64 = args.first().and_then(|a| a.parse().ok()).unwrap_or(5);
    let seed: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(201);
    println!("| scenario | method | straight | bent | occluded | (share of time) |");
    println!("|---|---|---|---|---|---|");
    for name in &args[2.min(args.len())..] {
        let sc = Scenario::builtin(name).unwrap_or_else(|_| {
            Scenario::from_toml_str(&std::fs::read_to_string(name).expect("a built-in name or a readable scenario file")).expect("a valid scenario file")
        });
        let mut sums = [[(0.0f64, 0usize); 3]; METHODS.len() + 1];
        // The tip axis' angular error (deg²) per phase, where the track has an axis.
        let mut heads = [[(0.0f64, 0usize); 3]; METHODS.len() + 1];
        // The position NEES (3 dof) per phase, where the track states a covariance.
        let mut nees = [[(0.0f64, 0usize); 3]; METHODS.len() + 1];
        for k in 0..runs {
            let rec = simulate(&sc, seed + k);
            let mut tracks = run(&rec, &METHODS, &Options::default()).expect("runs");
            // The yardstick: tiptrack given the true field (view::oracle).
            tracks.extend(run(&tiptrack_eval::view::oracle(&rec), &[MethodName::Tiptrack], &Options::default()).expect("runs"));
            for (m, t) in tracks.iter().enumerate() {
                let s = Scored::new(t, &rec.truth, WARMUP_NS);
                for (((t_ns, e), h), q) in s.t_ns.iter().zip(&s.err_mm).zip(&s.heading_err_deg).zip(&s.nees) {
                    let i = rec.truth.partition_point(|x| x.t_ns < *t_ns).min(rec.truth.len() - 1);
                    let tr = &rec.truth[i];
                    let phase = if tr.optical_occluded == Some(true) {
                        2
                    } else if tr.deflection_deg.unwrap_or(0.0).abs() >= 5.0 {
                        1
                    } else {
                        0
                    };
                    sums[m][phase].0 += e * e;
                    sums[m][phase].1 += 1;
                    if h.is_finite() {
                        heads[m][phase].0 += h * h;
                        heads[m][phase].1 += 1;
                    }
                    if q.is_finite() {
                        nees[m][phase].0 += q;
                        nees[m][phase].1 += 1;
                    }
                }
            }
        }
        for (m, method) in METHODS.iter().map(|m| m.name()).chain(["oracle"]).enumerate() {
            let total: usize = sums[m].iter().map(|s| s.1).sum();
            let cells: Vec<String> = sums[m].iter().map(|(s, n)| if *n > 0 { format!("{:.3}", (s / *n as f64).sqrt()) } else { "–".into() }).collect();
            let shares: Vec<String> = sums[m].iter().zip(PHASES).map(|((_, n), p)| format!("{p} {:.0}%", 100.0 * *n as f64 / total as f64)).collect();
            let axis: Vec<String> = heads[m].iter().map(|(s, n)| if *n > 0 { format!("{:.2}", (s / *n as f64).sqrt()) } else { "–".into() }).collect();
            let q: Vec<String> = nees[m].iter().map(|(s, n)| if *n > 0 { format!("{:.2}", s / *n as f64) } else { "–".into() }).collect();
            println!("| {name} | {method} | {} | {} | axis ° {} | NEES {} |", cells.join(" | "), shares.join(", "), axis.join(" / "), q.join(" / "));
        }
    }
}
