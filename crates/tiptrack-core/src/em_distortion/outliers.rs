//! Gates (fusion-math.md §5 NIS gate, χ² threshold; issue 12 "outliers gated and counted"): a sample
//! that is non-finite, outside the field generator's volume, jumps, or fails the NIS gate is rejected
//! with a counted reason and must never reach the bias state or the map.

use nalgebra::{Matrix3, Vector3};

use super::mahalanobis3;
use crate::stats::chi2_quantile;
use crate::Nanos;

/// Gate settings.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct GateConfig {
    /// NIS gate probability (e.g. 0.999 → χ²₃ threshold 16.27).
    pub nis_prob: f64,
    /// A sample more than this far from the coil's last accepted sample is a jump (mm).
    pub max_jump_mm: f64,
    /// The jump test applies only if the last accepted sample is at most this old (ns).
    pub jump_window_ns: Nanos,
    /// Field generator measurement volume, an axis-aligned box in the EM frame (mm).
    pub volume_min: Vector3<f64>,
    /// Upper corner of the volume box (mm).
    pub volume_max: Vector3<f64>,
}

impl Default for GateConfig {
    fn default() -> Self {
        // Aurora planar FG "cube" volume: 500 mm cube, 50 mm in front of the generator [M].
        GateConfig {
            nis_prob: 0.999,
            max_jump_mm: 20.0,
            jump_window_ns: 200_000_000,
            volume_min: Vector3::new(-250.0, -250.0, -550.0),
            volume_max: Vector3::new(250.0, 250.0, -50.0),
        }
    }
}

/// Why a sample was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rejection {
    /// NaN or infinite coordinates (a coil that vanished).
    NonFinite,
    /// Outside the field generator's volume.
    OutsideVolume,
    /// More than `max_jump_mm` from the last accepted sample (a pulled cable).
    Jump,
    /// NIS above the χ² gate.
    Nis,
}

/// Counts of rejections by reason, and of accepted samples.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RejectionCounts {
    /// Samples that passed every gate.
    pub accepted: u64,
    /// [`Rejection::NonFinite`].
    pub non_finite: u64,
    /// [`Rejection::OutsideVolume`].
    pub outside_volume: u64,
    /// [`Rejection::Jump`].
    pub jump: u64,
    /// [`Rejection::Nis`].
    pub nis: u64,
}

/// χ²(dof) gate threshold at probability `prob`.
pub fn nis_threshold(dof: usize, prob: f64) -> f64 {
    chi2_quantile(prob, dof as f64)
}

/// Samples in a row, from a gate's first, outside the volume with none ever inside, after which
/// the volume test is dropped: the sensor's frame is not the field generator's (PLUS reports a
/// tool relative to a reference coil, `…ToEMReference`, or a registration was applied upstream).
/// ~1 s at 40 Hz: no hand-held tool starts a session a second outside the volume and then enters.
pub const FOREIGN_FRAME_AFTER: u32 = 40;

/// Per-coil gate with counters.
#[derive(Clone, Debug)]
pub struct Gate {
    cfg: GateConfig,
    /// Samples outside the volume since the first, while none has been inside.
    outside_from_start: u32,
    inside_seen: bool,
    volume_checked: bool,
    threshold3: f64,
    last: Option<(Nanos, Vector3<f64>)>,
    counts: RejectionCounts,
    consecutive: u32,
}

impl Gate {
    /// A gate with no accepted sample yet.
    pub fn new(cfg: GateConfig) -> Self {
        Gate {
            cfg,
            outside_from_start: 0,
            inside_seen: false,
            volume_checked: true,
            threshold3: nis_threshold(3, cfg.nis_prob),
            last: None,
            counts: RejectionCounts::default(),
            consecutive: 0,
        }
    }

    /// The χ²₃ NIS threshold in use.
    pub fn nis_threshold3(&self) -> f64 {
        self.threshold3
    }

    /// Whether samples are still tested against the volume (false once the first
    /// `FOREIGN_FRAME_AFTER` were all outside it: the frame is not the field generator's).
    pub fn volume_checked(&self) -> bool {
        self.volume_checked
    }

    /// Counters so far.
    pub fn counts(&self) -> RejectionCounts {
        self.counts
    }

    /// Rejections in a row since the last accepted sample (the caller re-acquires, see [`Gate::rebase`]).
    pub fn consecutive_rejections(&self) -> u32 {
        self.consecutive
    }

    fn reject(&mut self, r: Rejection) -> Result<(), Rejection> {
        match r {
            Rejection::NonFinite => self.counts.non_finite += 1,
            Rejection::OutsideVolume => self.counts.outside_volume += 1,
            Rejection::Jump => self.counts.jump += 1,
            Rejection::Nis => self.counts.nis += 1,
        }
        self.consecutive += 1;
        Err(r)
    }

    /// Sample-level gates, in order: non-finite, outside the volume, jump. On success the sample
    /// becomes the reference for the next jump test, but is not yet counted as accepted: call
    /// [`Gate::check_nis`] (or [`Gate::accept`] if there is no innovation to test).
    pub fn check_sample(&mut self, t: Nanos, z: &Vector3<f64>) -> Result<(), Rejection> {
        if !z.iter().all(|v| v.is_finite()) {
            return self.reject(Rejection::NonFinite);
        }
        let inside = (0..3).all(|i| z[i] >= self.cfg.volume_min[i] && z[i] <= self.cfg.volume_max[i]);
        self.inside_seen |= inside;
        if !inside && self.volume_checked {
            if !self.inside_seen {
                self.outside_from_start += 1;
                self.volume_checked = self.outside_from_start < FOREIGN_FRAME_AFTER;
            }
            return self.reject(Rejection::OutsideVolume);
        }
        if let Some((t0, z0)) = self.last {
            if t - t0 <= self.cfg.jump_window_ns && (z - z0).norm() > self.cfg.max_jump_mm {
                return self.reject(Rejection::Jump);
            }
        }
        self.last = Some((t, *z));
        Ok(())
    }

    /// NIS gate ν'S⁻¹ν ≤ χ²₃(nis_prob); returns the NIS. A non-positive-definite S is `NonFinite`.
    pub fn check_nis(&mut self, nu: &Vector3<f64>, s: &Matrix3<f64>) -> Result<f64, Rejection> {
        let Some(e) = mahalanobis3(nu, s).filter(|e| e.is_finite()) else {
            self.reject(Rejection::NonFinite)?;
            unreachable!()
        };
        if e > self.threshold3 {
            self.reject(Rejection::Nis)?;
        }
        self.accept();
        Ok(e)
    }

    /// Count a sample as accepted.
    pub fn accept(&mut self) {
        self.counts.accepted += 1;
        self.consecutive = 0;
    }

    /// Take `z` as the new jump reference (after the caller decided the coil really moved, e.g. the
    /// optical confirms it, or after `consecutive_rejections` self-consistent jumps).
    pub fn rebase(&mut self, t: Nanos, z: &Vector3<f64>) {
        self.last = Some((t, *z));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tool_in_another_frame_than_the_field_generators_is_not_refused_for_ever() {
        // Reported relative to a reference coil: around the origin, "outside" the FG's volume.
        let mut g = Gate::new(GateConfig::default());
        let p = Vector3::new(10.0, -5.0, 3.0);
        for k in 0..FOREIGN_FRAME_AFTER as i64 {
            assert_eq!(g.check_sample(k * 25_000_000, &p), Err(Rejection::OutsideVolume));
        }
        assert!(!g.volume_checked());
        assert_eq!(g.check_sample(FOREIGN_FRAME_AFTER as i64 * 25_000_000, &p), Ok(()));
        assert_eq!(g.counts().outside_volume, FOREIGN_FRAME_AFTER as u64);
        // The other tests stay: a jump is still one.
        assert_eq!(g.check_sample(FOREIGN_FRAME_AFTER as i64 * 25_000_000 + 1, &(p + Vector3::new(30.0, 0.0, 0.0))), Err(Rejection::Jump));
        // A tool that was once inside keeps its volume test however long it is outside after.
        let mut g = Gate::new(GateConfig::default());
        assert_eq!(g.check_sample(0, &Vector3::new(0.0, 0.0, -200.0)), Ok(()));
        for k in 1..200 {
            assert_eq!(g.check_sample(k * 25_000_000, &Vector3::new(0.0, 0.0, -600.0 - k as f64)), Err(Rejection::OutsideVolume));
        }
        assert!(g.volume_checked());
    }

    #[test]
    fn every_reason_is_counted_and_nothing_else() {
        let mut g = Gate::new(GateConfig::default());
        let ok = Vector3::new(0.0, 0.0, -200.0);
        assert_eq!(g.check_sample(0, &ok), Ok(()));
        g.accept();
        assert_eq!(g.check_sample(1, &Vector3::new(f64::NAN, 0.0, -200.0)), Err(Rejection::NonFinite));
        assert_eq!(g.check_sample(2, &Vector3::new(0.0, 0.0, 10.0)), Err(Rejection::OutsideVolume));
        assert_eq!(g.check_sample(3, &(ok + Vector3::new(20.5, 0.0, 0.0))), Err(Rejection::Jump));
        assert_eq!(g.check_sample(4, &(ok + Vector3::new(19.5, 0.0, 0.0))), Ok(()));
        let s = Matrix3::identity();
        assert!((g.nis_threshold3() - 16.266).abs() < 1e-2);
        assert_eq!(g.check_nis(&Vector3::new(4.1, 0.0, 0.0), &s), Err(Rejection::Nis));
        assert_eq!(g.consecutive_rejections(), 4);
        assert_eq!(g.check_nis(&Vector3::new(3.9, 0.0, 0.0), &s), Ok(3.9 * 3.9));
        assert_eq!(g.check_nis(&Vector3::zeros(), &Matrix3::zeros()), Err(Rejection::NonFinite));
        let c = g.counts();
        assert_eq!((c.accepted, c.non_finite, c.outside_volume, c.jump, c.nis), (2, 2, 1, 1, 1));
        // An old reference does not make a legitimate fast move a jump.
        assert_eq!(g.check_sample(1_000_000_000, &(ok + Vector3::new(60.0, 0.0, 0.0))), Ok(()));
    }
}
