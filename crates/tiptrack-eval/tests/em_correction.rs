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
fn tiptrack_beats_the_uncorrected_em_and_fused_in_a_distorted_field() {
    for name in ["distortion", "or-hard"] {
        let p = pooled(name, 10, 101);
        p.print(name);
        let (t, f, e) = (p.of(MethodName::Tiptrack), p.of(MethodName::Fused), p.of(MethodName::EmRaw));
        assert!(t.rmse_mm < e.rmse_mm, "{name}: tiptrack {:.3} mm vs em_raw {:.3} mm", t.rmse_mm, e.rmse_mm);
        assert!(t.rmse_mm < f.rmse_mm, "{name}: tiptrack {:.3} mm vs fused {:.3} mm", t.rmse_mm, f.rmse_mm);
        // Every run learned from its shaft coil and corrected its tip coil.
        for c in p.corrections.iter().flatten() {
            assert!(c.frames > 100 && c.corrected > 100 && c.cov_eq26.is_some(), "{name}: {c:?}");
        }
    }
}
