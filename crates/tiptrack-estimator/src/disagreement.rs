//! The disagreement alarm: do two sensors' tips agree within what each says of itself?
//!
//! Each measurement z of sensor a (covariance R) is compared with every other live sensor b's
//! local track moved to its time (x_b, P_b): d = z − x_b, S = R + P_b. A wrong registration or a
//! tool mix-up is a bias, not noise, so the test is on d and S averaged over τ = 0.5 s
//! (exponential forgetting): T = d̄' S̄⁻¹ d̄. White noise averages out of d̄ while S̄ keeps its
//! full size, so T is small when the sensors agree; a constant offset b gives T → b' S⁻¹ b. The
//! alarm is raised above the χ²₃ quantile of 1 − 10⁻⁶ (30.7: with EM's 1.7 mm distortion
//! allowance in R, a 6 mm offset) and cleared below half of it. While raised, the fused output's
//! covariance carries d̄ d̄' (the disagreement is an error of one of them the fusion cannot see),
//! except where the method estimates that sensor's bias (`tiptrack`, `patent` and the EM).
//!
//! Compared: optical, em (not a tip coil on a flexible segment: a bend is not a disagreement),
//! position and ultrasound sensors.

use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// Averaging time constant, s.
const TAU_S: f64 = 0.5;
/// χ²₃ quantile of 1 − 10⁻⁶.
pub(crate) const ALARM_CHI2: f64 = 30.66;
/// Comparisons with S beyond 30 mm per axis are not taken (a 20 mm offset would be χ² < 1).
const MAX_S_TRACE_MM2: f64 = 3.0 * 30.0 * 30.0;

#[derive(Debug, Clone)]
struct Pair {
    a: usize,
    b: usize,
    last_ns: Option<i64>,
    /// d̄ = mean of (tip of a − tip of b), S̄ its mean stated covariance.
    d: Vector3<f64>,
    s: Matrix3<f64>,
    chi2: f64,
    alarm: bool,
    alarms: u64,
    last_alarm_ns: Option<i64>,
}

/// What a sensor's status says of its worst disagreement.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DisagreementStatus {
    /// The other sensor.
    pub with: String,
    /// Mean offset (this sensor's tip minus the other's), mm, and its norm.
    pub offset_mm: [f64; 3],
    pub offset_norm_mm: f64,
    /// d̄' S̄⁻¹ d̄ and the alarm's threshold.
    pub chi2: f64,
    pub threshold: f64,
    pub alarm: bool,
    /// Times the alarm was raised, and the last time (reference clock).
    pub alarms: u64,
    pub last_alarm_ns: Option<i64>,
}

impl DisagreementStatus {
    /// The alarm's threshold on χ².
    pub const THRESHOLD: f64 = ALARM_CHI2;
}

#[derive(Debug, Clone, Default)]
pub(crate) struct Disagreement {
    pairs: Vec<Pair>,
}

impl Disagreement {
    /// Pairs of the compared sensors (`compared[i]`).
    pub(crate) fn new(compared: &[bool]) -> Self {
        let mut pairs = Vec::new();
        for a in 0..compared.len() {
            for b in a + 1..compared.len() {
                if compared[a] && compared[b] {
                    pairs.push(Pair { a, b, last_ns: None, d: Vector3::zeros(), s: Matrix3::zeros(), chi2: 0.0, alarm: false, alarms: 0, last_alarm_ns: None });
                }
            }
        }
        Disagreement { pairs }
    }

    /// Whether `sensor` is compared with anyone.
    pub(crate) fn compares(&self, sensor: usize) -> bool {
        self.pairs.iter().any(|p| p.a == sensor || p.b == sensor)
    }

    /// Sensor `a`'s measurement at `t_ns` against sensor `b`'s track there: d = z_a − x_b, S.
    pub(crate) fn observe(&mut self, a: usize, b: usize, t_ns: i64, d: Vector3<f64>, s: Matrix3<f64>) {
        // A comparison this uncertain (an online clock's timing term before it has converged can be
        // metres) tells nothing of a disagreement, and averaged in it would hide one for seconds.
        if !(s.trace() <= MAX_S_TRACE_MM2 && d.iter().all(|v| v.is_finite())) {
            return;
        }
        let (lo, hi, d) = if a < b { (a, b, d) } else { (b, a, -d) };
        let Some(p) = self.pairs.iter_mut().find(|p| p.a == lo && p.b == hi) else { return };
        let w = match p.last_ns {
            None => 1.0,
            Some(last) if t_ns <= last => return,
            Some(last) => 1.0 - (-((t_ns - last) as f64 * 1e-9) / TAU_S).exp(),
        };
        p.last_ns = Some(t_ns);
        p.d += (d - p.d) * w;
        p.s += (s - p.s) * w;
        p.chi2 = p.s.try_inverse().map_or(0.0, |si| (p.d.transpose() * si * p.d)[(0, 0)]);

        if !p.alarm && p.chi2 > ALARM_CHI2 {
            p.alarm = true;
            p.alarms += 1;
            p.last_alarm_ns = Some(t_ns);
        } else if p.alarm && p.chi2 < ALARM_CHI2 / 2.0 {
            p.alarm = false;
        }
    }

    /// d̄ d̄' summed over the raised alarms between `sources`: what the fused covariance lacks.
    /// `corrected`: a sensor whose bias the method estimates (its disagreement is corrected, not
    /// missed).
    pub(crate) fn widening(&self, sources: &[usize], corrected: Option<usize>) -> Option<Matrix3<f64>> {
        let mut w = None::<Matrix3<f64>>;
        let counts = |p: &&Pair| p.alarm && sources.contains(&p.a) && sources.contains(&p.b) && corrected != Some(p.a) && corrected != Some(p.b);
        for p in self.pairs.iter().filter(counts) {
            *w.get_or_insert_with(Matrix3::zeros) += p.d * p.d.transpose();
        }
        w
    }

    /// The worst pair of `sensor` (largest χ²), as its status says it.
    pub(crate) fn status(&self, sensor: usize, names: &[String]) -> Option<DisagreementStatus> {
        let p = self.pairs.iter().filter(|p| (p.a == sensor || p.b == sensor) && p.last_ns.is_some()).max_by(|x, y| x.chi2.total_cmp(&y.chi2))?;
        let (other, sign) = if p.a == sensor { (p.b, 1.0) } else { (p.a, -1.0) };
        let d = p.d * sign;
        Some(DisagreementStatus {
            with: names[other].clone(),
            offset_mm: [d[0], d[1], d[2]],
            offset_norm_mm: d.norm(),
            chi2: p.chi2,
            threshold: ALARM_CHI2,
            alarm: p.alarm,
            alarms: p.alarms,
            last_alarm_ns: p.last_alarm_ns,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_offset_raises_the_alarm_and_noise_does_not() {
        let mut g = Disagreement::new(&[true, true]);
        let s = Matrix3::identity() * 1.2;
        // Agreeing sensors: ±1σ white noise; the mean stays near 0.
        for k in 0..200 {
            let n = if k % 2 == 0 { 1.1 } else { -1.1 };
            g.observe(0, 1, k * 25_000_000, Vector3::new(n, -n, n), s);
        }
        let names = ["a".to_string(), "b".to_string()];
        assert!(!g.status(0, &names).unwrap().alarm);
        // One comparison that says nothing (metres of timing uncertainty) is not averaged in.
        g.observe(0, 1, 200 * 25_000_000 - 1, Vector3::zeros(), Matrix3::identity() * 1e11);
        // Then 20 mm apart (a wrong registration): raised within 1 s.
        for k in 200..240 {
            g.observe(1, 0, k * 25_000_000, Vector3::new(-20.0, 0.0, 0.0), s);
        }
        let st = g.status(0, &names).unwrap();
        assert!(st.alarm && st.alarms == 1 && st.offset_mm[0] > 15.0, "{st:?}");
        assert!(g.widening(&[0, 1], None).unwrap()[(0, 0)] > 200.0);
        assert!(g.widening(&[0], None).is_none(), "only for outputs resting on both");
        assert!(g.widening(&[0, 1], Some(1)).is_none(), "not where the method corrects the bias");
    }
}
