//! Issue 12: the EM tip corrected by its shaft coils (methods `patent`, `tiptrack`), measured
//! against the truth on fixed seeds (101+, never looked at while building): what a user needs is a
//! tip nearer the truth than the uncorrected EM and than `fused` where the field is distorted, its
//! outliers caught and counted, and a covariance that says how good it is.

use tiptrack_eval::metrics::{summarize, Scored, Summary, WARMUP_NS};
use tiptrack_eval::methods::{run_with_corrections, Options};
use tiptrack_eval::MethodName;
use tiptrack_estimator::EmCorrectionStatus;
use tiptrack_sim::{simulate, Scenario};

const METHODS: [MethodName; 4] = [MethodName::EmRaw, MethodName::Fused, MethodName::Patent, MethodName::Tiptrack];

struct Pooled {
    summaries: Vec<(MethodName, Summary)>,
    /// Per run: each correcting method's status at the end.
    corrections: Vec<Vec<EmCorrectionStatus>>,
}

fn pooled(name: &str, runs: u64, seed: u64) -> Pooled {
    let sc = Scenario::builtin(name).unwrap();
    let mut scored: Vec<Vec<Scored>> = vec![Vec::new(); METHODS.len()];
    let mut corrections = Vec::new();
    for k in 0..runs {
        let rec = simulate(&sc, seed + k);
        let (tracks, c) = run_with_corrections(&rec, &METHODS, &Options::default()).unwrap();
        for (i, t) in tracks.iter().enumerate() {
            scored[i].push(Scored::new(t, &rec.truth, WARMUP_NS));
        }
        corrections.push(c);
    }
    let summaries = METHODS.iter().zip(&scored).map(|(m, s)| (*m, summarize(s))).collect();
    Pooled { summaries, corrections }
}

impl Pooled {
    fn of(&self, m: MethodName) -> &Summary {
        &self.summaries.iter().find(|(n, _)| *n == m).unwrap().1
    }

    fn print(&self, name: &str) {
        for (m, s) in &self.summaries {
            println!(
                "{name:<12} {:<9} RMSE {:>6.3}  p95 {:>6.3}  ANEES {:>7.2} [{:.2}, {:.2}]",
                m.name(),
                s.rmse_mm,
                s.p95_mm,
                s.anees,
                s.anees_band.0,
                s.anees_band.1
            );
        }
        for c in self.corrections.iter().flatten().take(2) {
            println!("{name:<12} {c:?}");
        }
    }

    fn total(&self, method: &str, f: impl Fn(&EmCorrectionStatus) -> u64) -> u64 {
        self.corrections.iter().flatten().filter(|c| c.method == method).map(f).sum()
    }
}

#[test]
fn tiptrack_beats_fused_where_the_tip_bends_and_the_raw_em_where_the_field_is_distorted() {
    // Where the tip is seen through a bent segment (nominal's random deflections, deflection) the
    // corrected tip coil carries the fused tip: below both fused and the patent's correction.
    for name in ["nominal", "deflection"] {
        let p = pooled(name, 10, 101);
        p.print(name);
        let (t, f, pa) = (p.of(MethodName::Tiptrack), p.of(MethodName::Fused), p.of(MethodName::Patent));
        assert!(t.rmse_mm < f.rmse_mm && t.p95_mm < f.p95_mm, "{name}: tiptrack {:.3}/{:.3} mm vs fused {:.3}/{:.3}", t.rmse_mm, t.p95_mm, f.rmse_mm, f.p95_mm);
        assert!(t.rmse_mm < pa.rmse_mm, "{name}: tiptrack {:.3} mm vs patent {:.3} mm", t.rmse_mm, pa.rmse_mm);
    }
    // In a strongly distorted field (2–2.5 mm, moving metal) it stays well below the uncorrected EM
    // (it does not beat fused there: the shaft coil's field is not the tip's, see the report).
    for name in ["distortion", "or-hard"] {
        let p = pooled(name, 10, 101);
        p.print(name);
        let (t, e) = (p.of(MethodName::Tiptrack), p.of(MethodName::EmRaw));
        assert!(t.rmse_mm < 0.8 * e.rmse_mm, "{name}: tiptrack {:.3} mm vs em_raw {:.3} mm", t.rmse_mm, e.rmse_mm);
        // Every run learned from its shaft coil and corrected its tip coil; Eq. 26's covariance is
        // reported and is not the corrected one.
        for c in p.corrections.iter().flatten() {
            assert!(c.frames > 100 && c.corrected > 100, "{name}: {c:?}");
            assert!(c.cov_eq26.is_some() && c.cov_eq26 != c.cov_corrected, "{name}: {c:?}");
        }
    }
}

#[test]
fn outliers_and_changes_are_gated_and_counted() {
    // or-realistic: EM outliers 0.2 % (5–30 mm), a coil slip, moving metal.
    let p = pooled("or-realistic", 10, 101);
    p.print("or-realistic");
    let jumps = p.total("tiptrack", |c| c.tip_gate.jump + c.coil_gate.jump);
    let nis = p.total("tiptrack", |c| c.tip_gate.nis + c.coil_gate.nis);
    let changes = p.total("tiptrack", |c| c.inflations + c.resets);
    assert!(jumps > 0 && nis > 0 && changes > 0, "jumps {jumps}, nis {nis}, changes {changes}");
    // Gated, not thrown away: most samples pass.
    let accepted = p.total("tiptrack", |c| c.tip_gate.accepted);
    let rejected = p.total("tiptrack", |c| c.tip_gate.rejected());
    assert!(rejected * 20 < accepted, "tip coil: {rejected} rejected of {}", accepted + rejected);
    // The patent method has no gates.
    assert_eq!(p.total("patent", |c| c.tip_gate.rejected() + c.coil_gate.rejected()), 0);
}

#[test]
fn the_tip_coil_learns_its_own_field_and_bridges_the_blackout_better_than_the_raw_em() {
    // or-hard: a 10 s optical blackout with a 60° bend inside it and moving metal. The shaft
    // coil's map knows the field where the shaft has been; where the optical is lost the tip coil
    // is corrected by what it learned itself while straight and seen.
    let p = pooled("or-hard", 10, 101);
    p.print("or-hard");
    let (t, e) = (p.of(MethodName::Tiptrack), p.of(MethodName::EmRaw));
    let (to, eo) = (t.rmse_occluded_mm.unwrap(), e.rmse_occluded_mm.unwrap());
    println!("occluded: tiptrack {to:.3} mm, em_raw {eo:.3} mm");
    assert!(to < 0.8 * eo, "while occluded: tiptrack {to:.3} mm vs em_raw {eo:.3} mm");
    for c in p.corrections.iter().flatten().filter(|c| c.method == "tiptrack") {
        assert!(c.tip_learned > 500 && c.tip_map_points > 3, "the tip coil's own map learned: {c:?}");
    }
    // The patent method has no such map.
    assert_eq!(p.total("patent", |c| c.tip_learned), 0);
}

/// A room none of the built-ins is: a longer instrument (420 mm shaft, 40 mm flexible tip, the
/// handle coil EM0 at 90 mm) with the field generator turned away, so that EM0 is out of the
/// volume about half the time and the tip coil now and then; a small marker; a deeper, wider
/// workspace. Found by running rooms of our own making (seeds 501–510); checked on 601–603.
const COILS_LEAVE_THE_VOLUME: &str = r#"
name = "coils-leave-the-volume"
duration_s = 60.0
[frames]
em_tracker_to_reference = { translation_mm = [-60, 300, -1400], rotation_deg = [-80, 10, -20] }
[instrument]
rigid_length_mm = 420.0
flexible_length_mm = 40.0
em0_mm = 90.0
em1_mm = 410.0
em2_from_tip_mm = 3.0
marker_offset_mm = [10.0, 60.0, 15.0]
marker_radius_mm = 30.0
[motion]
fulcrum_mm = [40.0, 20.0, -1450.0]
depth_mm = [60.0, 200.0]
pivot_deg = 30.0
[motion.random_deflections]
per_minute = 2.0
angle_deg = [20.0, 70.0]
[distortion]
static_rms_mm = 2.0
[sensors.optical]
random_occlusions = { per_minute = 3.0, min_s = 0.5, max_s = 5.0 }
[sensors.em]
clock = { offset_ms = 60.0, drift_ppm = 20.0, jitter_ms = 0.5 }
"#;

#[test]
fn coils_that_leave_the_volume_neither_poison_the_map_nor_leave_a_coasting_track_as_the_tip() {
    // Two failures this room showed (issue 12): the distortion map's change alarms grew its state
    // past the prior (P ← f·P) until it predicted a confident 15–90 mm bias at a coil whose field
    // was 1 mm off, and a tip coil back from outside the volume after 1.6 s was gated against its
    // coasted track, which meanwhile was the output, 0.5 m off. `tiptrack` must stay no worse than
    // `fused` (no correction) here: its RMSE pooled, and its worst error per run within twice
    // `fused`'s (before: 163 mm against 23 mm on seed 602).
    let sc = Scenario::from_toml_str(COILS_LEAVE_THE_VOLUME).unwrap();
    let methods = [MethodName::Fused, MethodName::Tiptrack];
    let mut scored: Vec<Vec<Scored>> = vec![Vec::new(); 2];
    for seed in 601..=603 {
        let rec = simulate(&sc, seed);
        let (tracks, _) = run_with_corrections(&rec, &methods, &Options::default()).unwrap();
        let s: Vec<Scored> = tracks.iter().map(|t| Scored::new(t, &rec.truth, WARMUP_NS)).collect();
        let (fused, tiptrack) = (summarize(&s[0..1]), summarize(&s[1..2]));
        println!("seed {seed}: fused RMSE {:.3} max {:.2}; tiptrack RMSE {:.3} max {:.2}", fused.rmse_mm, fused.max_mm, tiptrack.rmse_mm, tiptrack.max_mm);
        assert!(tiptrack.max_mm <= 2.0 * fused.max_mm, "seed {seed}: tiptrack's worst {:.1} mm against fused's {:.1}", tiptrack.max_mm, fused.max_mm);
        for (k, x) in s.into_iter().enumerate() {
            scored[k].push(x);
        }
    }
    let (fused, tiptrack) = (summarize(&scored[0]), summarize(&scored[1]));
    assert!(tiptrack.rmse_mm <= fused.rmse_mm, "tiptrack RMSE {:.3} against fused {:.3}", tiptrack.rmse_mm, fused.rmse_mm);
}
