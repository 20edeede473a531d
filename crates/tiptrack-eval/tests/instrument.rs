//! The simulated operating room: what each method does on `nominal` and through occlusions.

use tiptrack_eval::metrics::{Scored, WARMUP_NS};
use tiptrack_eval::{methods, MethodName, Options};
use tiptrack_sim::{simulate, Recording, Scenario};

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len() as f64).sqrt()
}

/// Errors of a scored track at the times `keep` selects.
fn errors(s: &Scored, keep: impl Fn(i64) -> bool) -> Vec<f64> {
    s.t_ns.iter().zip(&s.err_mm).filter(|(t, _)| keep(**t)).map(|(_, e)| *e).collect()
}

fn run(rec: &Recording, m: &[MethodName]) -> Vec<Scored> {
    methods::run(rec, m, &Options::default()).unwrap().iter().map(|t| Scored::new(t, &rec.truth, WARMUP_NS)).collect()
}

#[test]
fn nominal_fused_beats_em_raw_and_optical_rigid_is_fine_while_visible_and_straight() {
    let mut sc = Scenario::builtin("nominal").unwrap();
    sc.duration_s = 30.0;
    let rec = simulate(&sc, 11);
    let s = run(&rec, &[MethodName::EmRaw, MethodName::OpticalRigid, MethodName::Fused]);
    let ev = &rec.header.events;
    // Visible and straight: outside occlusions (plus 0.5 s to recover) and deflections.
    let quiet = |t: i64| {
        !ev.occlusions_ns.iter().any(|o| t >= o[0] && t < o[1] + 500_000_000) && !ev.deflections.iter().any(|d| t >= d.start_ns && t <= d.end_ns)
    };
    let (em, opt, fused) = (rms(&errors(&s[0], quiet)), rms(&errors(&s[1], quiet)), rms(&errors(&s[2], quiet)));
    let (em_all, fused_all) = (rms(&s[0].err_mm), rms(&s[2].err_mm));
    eprintln!(
        "nominal, while visible and straight: em_raw {em:.3} mm, optical_rigid {opt:.3} mm, fused {fused:.3} mm (RMSE); \
         over the whole run em_raw {em_all:.3}, fused {fused_all:.3}"
    );
    // Where its models hold, fusion beats the distorted EM. (Over the whole run, deflections
    // included, it does not on the realistic room: seed 11, em_raw 1.72 vs fused 2.15 mm — the
    // rigid optical model is wrong while the tip bends, and nothing models the bend yet.)
    assert!(fused < em, "fused {fused} should beat em_raw {em} while visible and straight");
    // Marker jitter through a ~370 mm lever arm, plus up to one frame period and 14 ms latency held.
    assert!(opt < 2.0, "optical_rigid while visible: {opt} mm");
}

#[test]
fn occlusion_optical_rigid_error_grows_and_fused_stays_bounded() {
    let mut sc = Scenario::builtin("occlusion").unwrap();
    sc.sensors.optical.random_occlusions.per_minute = 0.0;
    sc.duration_s = 40.0; // the 15 s blackout from 20 s
    let rec = simulate(&sc, 5);
    let s = run(&rec, &[MethodName::OpticalRigid, MethodName::Fused]);
    let ms = 1_000_000i64;
    let window = |a: i64, b: i64| move |t: i64| t >= a * ms && t < b * ms;
    let before = errors(&s[0], window(15_000, 20_000));
    let early = errors(&s[0], window(20_100, 22_000));
    let late = errors(&s[0], window(30_000, 35_000));
    let (b, e, l) = (rms(&before), rms(&early), rms(&late));
    eprintln!("optical_rigid RMSE: before {b:.2} mm, first 2 s of the blackout {e:.2} mm, last 5 s {l:.2} mm");
    assert!(e > 2.0 * b && l > 2.0 * b, "optical_rigid must degrade when its only sensor is blind");
    let fused_in = errors(&s[1], window(20_000, 35_000));
    let worst = fused_in.iter().cloned().fold(0.0, f64::max);
    eprintln!("fused during the blackout: RMSE {:.2} mm, max {worst:.2} mm", rms(&fused_in));
    assert!(worst < 10.0 && rms(&fused_in) < 3.0, "fused must stay bounded on EM alone");
}
