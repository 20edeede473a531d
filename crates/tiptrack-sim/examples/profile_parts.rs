//! Where `simulate` spends its time: `cargo run --release -p tiptrack-sim --example profile_parts`.

use std::time::Instant;

use tiptrack_sim::scenario::DistortionKind;
use tiptrack_sim::{simulate, Scenario, World};

fn best(runs: u64, mut f: impl FnMut(u64)) -> f64 {
    (0..runs).map(|seed| {
        let t = Instant::now();
        f(seed);
        t.elapsed().as_secs_f64() * 1e3
    }).fold(f64::INFINITY, f64::min)
}

fn main() {
    let s = Scenario::builtin("or-hard").unwrap();
    println!("simulate or-hard: {:.2} ms", best(10, |seed| { std::hint::black_box(simulate(&s, seed)); }));
    let mut p = s.clone();
    p.distortion.kind = DistortionKind::Polynomial;
    println!("simulate or-hard, polynomial field: {:.2} ms", best(10, |seed| { std::hint::black_box(simulate(&p, seed)); }));
    println!("World::new: {:.2} ms", best(10, |seed| { std::hint::black_box(World::new(&s, seed)); }));
    let w = World::new(&s, 1);
    let m = w.instrument().unwrap();
    println!("6000 states: {:.2} ms", best(5, |_| for k in 0..6000 { std::hint::black_box(m.state(k * 10_000_000)); }));
    println!("6000 tip velocities: {:.2} ms", best(5, |_| for k in 0..6000 { std::hint::black_box(m.tip_velocity(k * 10_000_000)); }));
    let tip = m.state(0).frames.tip;
    println!("10000 EM errors: {:.2} ms", best(5, |_| for k in 0..10000 { std::hint::black_box(w.em_error(&tip, k)); }));
    println!("6000 truths: {:.2} ms", best(5, |_| for k in 0..6000 { std::hint::black_box(w.truth(k * 10_000_000)); }));
}
