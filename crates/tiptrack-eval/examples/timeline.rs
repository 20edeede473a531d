//! Where in time the tip error comes from: per-second RMSE of em_raw and tiptrack beside the truth's
//! distortion at EM1 and EM2, the bend and the occlusion, pooled over RUNS seeds from SEED:
//! `cargo run --release -p tiptrack-eval --example timeline -- SCENARIO RUNS SEED [truth]`
//! (a diagnostic: reads the truth, as every evaluation does; the estimator never sees it).

use tiptrack_eval::methods::{ClockSource, Options};
use tiptrack_eval::metrics::{Scored, WARMUP_NS};
use tiptrack_eval::MethodName;
use tiptrack_sim::{simulate, Scenario};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args.first().map_or("or-hard", String::as_str);
    let runs: u64 = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(3);
    let seed: u64 = args.get(2).and_then(|a| a.parse().ok()).unwrap_or(1);
    let clocks = if args.get(3).map(String::as_str) == Some("truth") { ClockSource::Truth } else { ClockSource::Online };
    let sc = if name.ends_with(".toml") { Scenario::from_toml_str(&std::fs::read_to_string(name).expect("reads")).expect("a scenario") } else { Scenario::builtin(name).expect("a built-in scenario") };
    let methods = if std::env::var("PATENT").is_ok() { vec![MethodName::EmRaw, MethodName::Fused, MethodName::Tiptrack, MethodName::Patent] } else { vec![MethodName::EmRaw, MethodName::Fused, MethodName::Tiptrack] };
    let secs = sc.duration_s.ceil() as usize;
    // per second: [err² per method], |d1|², |d2|², |d2−d1|², bend, occluded share, count
    let mut acc = vec![[0.0f64; 10]; secs];
    for k in 0..runs {
        let rec = simulate(&sc, seed + k);
        let mut rec = if std::env::var("ORACLE").is_ok() { tiptrack_eval::view::oracle(&rec) } else { rec };
        if let Ok(names) = std::env::var("TRUECAL") {
            for n in names.split(',') {
                if let Some(m) = rec.header.events.true_frames.get(n).copied() {
                    rec.header.frames.insert(n.to_string(), m);
                }
            }
        }
        if k == 0 && std::env::var("MEAS").is_ok() {
            measurements_report(&rec);
        }
        let mut opts = Options { clocks, rigid: std::env::var("RIGID").is_ok(), q_mm2_s3: std::env::var("Q").ok().and_then(|q| q.parse().ok()), ..Options::default() };
        if std::env::var("NOFLEX").is_ok() || std::env::var("NOUS").is_ok() {
            let mut c = opts.config_for(&rec);
            if std::env::var("NOFLEX").is_ok() {
                c.sensors.iter_mut().for_each(|s| s.flexible = None);
            }
            if std::env::var("NOUS").is_ok() {
                c.sensors.retain(|s| s.kind != tiptrack_estimator::SensorKind::Us);
            }
            opts.config = Some(c);
        }
        let (tracks, corr) = tiptrack_eval::methods::run_with_corrections(&rec, &methods, &opts).expect("runs");
        if let Ok(w) = std::env::var("INSPECT") {
            let w: Vec<f64> = w.split(',').map(|x| x.parse().unwrap()).collect();
            for c in &corr {
                println!("{} tip_gate {:?} coil_gate {:?} inflations {} resets {}", c.method, c.tip_gate, c.coil_gate, c.inflations, c.resets);
            }
            for (i, t) in tracks[2].t_ns.iter().enumerate() {
                let ts = *t as f64 * 1e-9;
                if ts < w[0] || ts > w[1] { continue; }
                let x = tiptrack_eval::metrics::truth_at(&rec.truth, *t).unwrap();
                let f = tracks[1].t_ns.iter().position(|u| u == t).map(|j| tracks[1].tip_mm[j]).unwrap_or([f64::NAN; 3]);
                let tt = tracks[2].tip_mm[i];
                let c = tracks[2].cov_mm2[i];
                println!("{ts:.3} tiptrack err [{:6.2} {:6.2} {:6.2}] sd {:.2} fused err [{:6.2} {:6.2} {:6.2}]", tt[0]-x[0], tt[1]-x[1], tt[2]-x[2], (c[0][0]+c[1][1]+c[2][2]).sqrt(), f[0]-x[0], f[1]-x[1], f[2]-x[2]);
            }
        }
        let scored: Vec<Scored> = tracks.iter().map(|t| Scored::new(t, &rec.truth, WARMUP_NS)).collect();
        if std::env::var("SUMMARY").is_ok() {
            for (m, sc) in methods.iter().zip(&scored) {
                let s = tiptrack_eval::metrics::summarize(std::slice::from_ref(sc));
                let mut worst: Vec<(f64, i64, bool)> = sc.err_mm.iter().zip(&sc.t_ns).zip(&sc.occluded).map(|((e, t), o)| (*e, *t, *o)).collect();
                worst.sort_by(|a, b| b.0.total_cmp(&a.0));
                println!("  worst {:?}", &worst[..3.min(worst.len())]);
                println!("seed {} {} rmse {:.3} occluded {:?} n_occl {}", seed + k, m.name(), s.rmse_mm, s.rmse_occluded_mm, sc.occluded.iter().filter(|o| **o).count());
            }
        }
        for t_ns in scored[0].t_ns.iter() {
            let s = (*t_ns as f64 * 1e-9) as usize;
            if s >= secs {
                continue;
            }
            let j = rec.truth.partition_point(|x| x.t_ns < *t_ns).min(rec.truth.len() - 1);
            let tr = &rec.truth[j];
            let errs: Vec<f64> = (0..3).map(|m| scored[m].t_ns.iter().position(|t| t == t_ns).map_or(f64::NAN, |p| scored[m].err_mm[p])).collect();
            if errs.iter().any(|e| e.is_nan()) {
                continue; // compared where every method has an output
            }
            let a = &mut acc[s];
            for (m, e) in errs.iter().enumerate() {
                a[m] += e * e;
            }
            if let Some(d) = tr.em_distortion_mm {
                let n = |v: [f64; 3]| v.iter().map(|x| x * x).sum::<f64>();
                a[3] += n(d[1]);
                a[4] += n(d[2]);
                a[5] += n([d[2][0] - d[1][0], d[2][1] - d[1][1], d[2][2] - d[1][2]]);
            }
            a[6] += tr.deflection_deg.unwrap_or(0.0).abs();
            a[7] += if tr.optical_occluded == Some(true) { 1.0 } else { 0.0 };
            a[8] += 1.0;
            a[9] += tr.tip_velocity_mm_s.iter().map(|x| x * x).sum::<f64>();
        }
    }
    let tot = |m: usize, occl: Option<bool>| {
        let (mut e, mut n) = (0.0, 0.0);
        for a in &acc {
            // per-second bins are wholly occluded or not, nearly: split by the share
            let w = match occl { Some(true) => a[7], Some(false) => a[8] - a[7], None => a[8] };
            if a[8] > 0.0 {
                e += a[m] / a[8] * w;
                n += w;
            }
        }
        (e / n).sqrt()
    };
    for (m, label) in ["em_raw", "fused", "tiptrack"].iter().enumerate() {
        println!("{label}: all {:.3} seen {:.3} occluded {:.3}", tot(m, None), tot(m, Some(false)), tot(m, Some(true)));
    }
    println!("{name} {runs} runs from seed {seed}, clocks {}", clocks.name());
    println!("  s | em_raw | fused | tiptrack | |d_EM1| | |d_EM2| | |d2-d1| | bend° | occl | speed");
    for (s, a) in acc.iter().enumerate() {
        let n = a[8];
        if n == 0.0 {
            continue;
        }
        let r = |x: f64| (x / n).sqrt();
        println!("{s:3} | {:6.2} | {:5.2} | {:8.2} | {:7.2} | {:7.2} | {:7.2} | {:5.1} | {:.2} | {:5.1}", r(a[0]), r(a[1]), r(a[2]), r(a[3]), r(a[4]), r(a[5]), a[6] / n, a[7] / n, r(a[9]));
    }
}

/// `MEAS=1`: each sensor's tip measurements against the truth over the run (first seed).
#[allow(dead_code)]
pub fn measurements_report(rec: &tiptrack_sim::Recording) {
    let m = tiptrack_eval::methods::measurements(rec, &Options::default()).expect("runs");
    for (k, name) in m.sensors.iter().enumerate() {
        let mut bins = std::collections::BTreeMap::<i64, (f64, f64, usize, usize)>::new();
        for x in m.measurements.iter().filter(|x| x.sensor == k) {
            let j = rec.truth.partition_point(|t| t.t_ns < x.t_ns).min(rec.truth.len() - 1);
            let e = x.z - tiptrack_core::Vector::<3>::from(rec.truth[j].tip_mm);
            let nees = x.r.try_inverse().map_or(f64::NAN, |ri| (e.transpose() * ri * e)[(0, 0)]);
            let b = bins.entry(x.t_ns / 5_000_000_000).or_default();
            b.0 += e.norm_squared();
            b.1 += nees;
            b.2 += 1;
            b.3 += usize::from(nees > 16.27);
        }
        println!("{name}: per 5 s: rmse mm / mean NEES / count / NEES>16.3");
        for (b, (e2, n, c, out)) in bins {
            println!("  {:3}s {:6.2} {:8.2} {:5} {:4}", b * 5, (e2 / c as f64).sqrt(), n / c as f64, c, out);
        }
    }
}
