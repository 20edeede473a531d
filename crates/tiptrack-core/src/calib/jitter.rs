//! A tracker's white noise (jitter) measured from a recording of a moving tool: the residual of
//! each pose from a cubic fitted over its neighbours in time (a local polynomial high-pass,
//! Savitzky & Golay 1964), scaled by √(1 − h) (h: the centre's hat value: the fit took part of
//! its own noise), then a robust scale per axis (1.4826 × median |r|, Rousseeuw & Croux 1993) so
//! that the samples of a fast move the cubic does not follow, and outliers, do not count.
//! Orientation: the same on the rotation vector of each neighbour relative to the centre pose, in
//! the tool's own frame (a chart at each sample: no wrapping).
//!
//! It is the noise of one sample against its neighbours, not the tracker's accuracy: a bias that
//! is the same over a window (a marker's systematic error, a field's distortion) is not in it.
//! That is what a filter's measurement covariance R is for; what the datasheet's RMS adds is a
//! bias, which the estimator learns (the EM against the optical) or is told (a calibration's σ).

use nalgebra::{Matrix3, Matrix4, Vector3, Vector4};

use super::error::CalibError;
use crate::Nanos;

/// Neighbours on each side of the centre (7 samples: 0.3 s at 20 Hz; over 11 a cubic missed
/// 94 mm/s sweeps by 0.04 mm, as much as a good marker's jitter).
pub const HALF_WINDOW: usize = 3;
/// A window is used when its samples are no farther apart than this × the median interval (a
/// gap in the recording would put a cubic over an unseen move).
const GAP_FACTOR: f64 = 2.5;
/// Consistency factor of the median absolute value for a Gaussian.
const MAD_TO_SD: f64 = 1.4826;

/// What [`pose_jitter`] measured: σ per axis, mm and degrees (the tracker's axes for the
/// position, the tool's for the orientation), their RMS over the axes, and the windows used.
#[derive(Debug, Clone, PartialEq)]
pub struct Jitter {
    pub position_sd_mm: [f64; 3],
    pub orientation_sd_deg: [f64; 3],
    pub position_rms_sd_mm: f64,
    pub orientation_rms_sd_deg: f64,
    pub windows: usize,
}

/// The jitter of `poses` (ToolToTracker, 4×4) at `t_ns` (strictly increasing).
pub fn pose_jitter(t_ns: &[Nanos], poses: &[Matrix4<f64>]) -> Result<Jitter, CalibError> {
    const WHAT: &str = "jitter";
    if t_ns.len() != poses.len() {
        return Err(CalibError::LengthMismatch { what: WHAT, a: "t_ns", n_a: t_ns.len(), b: "poses", n_b: poses.len() });
    }
    let n = t_ns.len();
    let need = 4 * (2 * HALF_WINDOW + 1);
    if n < need {
        return Err(CalibError::TooFew { what: WHAT, items: "poses", need, got: n });
    }
    for (i, p) in poses.iter().enumerate() {
        if !p.iter().all(|v| v.is_finite()) {
            return Err(CalibError::NonFinite { what: WHAT, input: "poses", index: i });
        }
    }
    if let Some(i) = t_ns.windows(2).position(|w| w[1] <= w[0]) {
        return Err(CalibError::BadParameter { name: "t_ns", value: (i + 1) as f64, why: "time stamps must increase (this index does not)" });
    }
    let mut dt: Vec<Nanos> = t_ns.windows(2).map(|w| w[1] - w[0]).collect();
    dt.sort_unstable();
    let max_step = GAP_FACTOR * dt[dt.len() / 2] as f64;

    let k = HALF_WINDOW;
    let (mut pos, mut rot): (Vec<[f64; 3]>, Vec<[f64; 3]>) = (Vec::new(), Vec::new());
    for c in k..n - k {
        if t_ns[c - k..=c + k].windows(2).any(|p| (p[1] - p[0]) as f64 > max_step) {
            continue;
        }
        if let Some((rp, rr)) = window_residual(&t_ns[c - k..=c + k], &poses[c - k..=c + k]) {
            pos.push(rp);
            rot.push(rr);
        }
    }
    if pos.len() < 2 * (2 * HALF_WINDOW + 1) {
        return Err(CalibError::TooFew { what: "jitter (windows without a gap)", items: "windows", need: 2 * (2 * HALF_WINDOW + 1), got: pos.len() });
    }
    Ok(robust_jitter(&pos, &rot))
}

/// The residual of the centre of one window of exactly 2·HALF_WINDOW + 1 poses from the cubic through
/// all of them, scaled by 1/√(1 − h): position (mm, tracker axes) and rotation (rad, the centre's
/// tool axes). `None` when the cubic is not determined (times too close).
fn window_residual(t_ns: &[Nanos], poses: &[Matrix4<f64>]) -> Option<([f64; 3], [f64; 3])> {
    const W: usize = 2 * HALF_WINDOW + 1;
    let c = HALF_WINDOW;
    // The cubic's design in time relative to the centre (seconds), and the centre's row of
    // the hat matrix H = A (A'A)⁻¹ A': the weights that give the fitted value at the centre.
    // (Arrays: the online estimate runs this at every pose.)
    let s: [f64; W] = std::array::from_fn(|i| (t_ns[i] - t_ns[c]) as f64 * 1e-9);
    let mut ata = Matrix4::<f64>::zeros();
    for &x in &s {
        let a = Vector4::new(1.0, x, x * x, x * x * x);
        ata += a * a.transpose();
    }
    let inv = ata.try_inverse()?;
    // The centre is at x = 0: its design row is e₁, so its fitted value is e₁'(A'A)⁻¹A'y.
    let weights: [f64; W] = s.map(|x| (inv.row(0) * Vector4::new(1.0, x, x * x, x * x * x))[0]);
    let h = weights[c];
    if !(h < 1.0) {
        return None;
    }
    let scale = 1.0 / (1.0 - h).sqrt();
    let r_c = poses[c].fixed_view::<3, 3>(0, 0).into_owned();
    let mut fp = Vector3::zeros();
    let mut fr = Vector3::zeros();
    for (w, pose) in weights.iter().zip(poses) {
        fp += *w * pose.fixed_view::<3, 1>(0, 3).into_owned();
        fr += *w * log_so3(&(r_c.transpose() * pose.fixed_view::<3, 3>(0, 0)));
    }
    let rp = (poses[c].fixed_view::<3, 1>(0, 3).into_owned() - fp) * scale;
    // The centre's own relative rotation is the identity: its residual is −(fitted value).
    let rr = -fr * scale;
    Some((rp.into(), rr.into()))
}

/// The robust σ per axis (1.4826 × median |r|) of window residuals, and their RMS over the axes.
fn robust_jitter(pos: &[[f64; 3]], rot: &[[f64; 3]]) -> Jitter {
    let robust = |v: &[[f64; 3]], axis: usize| {
        let mut a: Vec<f64> = v.iter().map(|r| r[axis].abs()).collect();
        let m = a.len() / 2;
        MAD_TO_SD * *a.select_nth_unstable_by(m, f64::total_cmp).1
    };
    let position_sd_mm = [0, 1, 2].map(|a| robust(pos, a));
    let orientation_sd_deg = [0, 1, 2].map(|a| robust(rot, a).to_degrees());
    let rms = |v: [f64; 3]| (v.iter().map(|x| x * x).sum::<f64>() / 3.0).sqrt();
    Jitter { position_rms_sd_mm: rms(position_sd_mm), orientation_rms_sd_deg: rms(orientation_sd_deg), position_sd_mm, orientation_sd_deg, windows: pos.len() }
}

/// Windows an [`OnlineJitter`] keeps the residuals of.
pub const ONLINE_MEMORY: usize = 400;
/// Windows before an [`OnlineJitter`] states a figure (its MAD's relative σ ~1.17/√n: 15 %).
pub const ONLINE_MIN_WINDOWS: usize = 60;
/// An [`OnlineJitter`] re-estimates after this many new windows.
const ONLINE_EVERY: usize = 20;

/// [`pose_jitter`] as the samples arrive: the residual of each window of the last
/// 2·HALF_WINDOW + 1 poses (a window with a gap, an interval beyond GAP_FACTOR × the window's
/// median one, is skipped) and the robust σ over the last ONLINE_MEMORY of them, re-estimated
/// every ONLINE_EVERY windows once there are ONLINE_MIN_WINDOWS.
#[derive(Debug, Clone, Default)]
pub struct OnlineJitter {
    times: std::collections::VecDeque<Nanos>,
    poses: std::collections::VecDeque<Matrix4<f64>>,
    pos: std::collections::VecDeque<[f64; 3]>,
    rot: std::collections::VecDeque<[f64; 3]>,
    fresh: usize,
    estimate: Option<Jitter>,
}

impl OnlineJitter {
    pub fn new() -> Self {
        Self::default()
    }

    /// One pose (ToolToTracker) at `t_ns`; a pose not after the last one, or not finite, is
    /// ignored. Returns whether the estimate changed.
    pub fn push(&mut self, t_ns: Nanos, pose: &Matrix4<f64>) -> bool {
        if self.times.back().is_some_and(|t| t_ns <= *t) || !pose.iter().all(|v| v.is_finite()) {
            return false;
        }
        const W: usize = 2 * HALF_WINDOW + 1;
        self.times.push_back(t_ns);
        self.poses.push_back(*pose);
        if self.times.len() > W {
            self.times.pop_front();
            self.poses.pop_front();
        }
        if self.times.len() < W {
            return false;
        }
        let t = self.times.make_contiguous();
        let mut dt: [Nanos; W - 1] = std::array::from_fn(|i| t[i + 1] - t[i]);
        dt.sort_unstable();
        let median = (dt[(W - 1) / 2 - 1] + dt[(W - 1) / 2]) as f64 / 2.0;
        if dt[W - 2] as f64 > GAP_FACTOR * median {
            return false;
        }
        let Some((rp, rr)) = window_residual(t, self.poses.make_contiguous()) else { return false };
        self.pos.push_back(rp);
        self.rot.push_back(rr);
        if self.pos.len() > ONLINE_MEMORY {
            self.pos.pop_front();
            self.rot.pop_front();
        }
        self.fresh += 1;
        if self.pos.len() < ONLINE_MIN_WINDOWS || (self.estimate.is_some() && self.fresh < ONLINE_EVERY) {
            return false;
        }
        self.fresh = 0;
        self.estimate = Some(robust_jitter(self.pos.make_contiguous(), self.rot.make_contiguous()));
        true
    }

    /// The jitter of the recent windows, once there are enough.
    pub fn estimate(&self) -> Option<&Jitter> {
        self.estimate.as_ref()
    }

    /// Window residuals held now.
    pub fn windows(&self) -> usize {
        self.pos.len()
    }
}

/// The rotation vector of a rotation matrix, for the small turns between neighbouring poses: a
/// file's matrices are orthonormal to its float precision only, where acos of the trace's
/// (tr − 1)/2 just above 1 is NaN; the skew part, scaled by θ/sin θ, is not.
fn log_so3(m: &Matrix3<f64>) -> Vector3<f64> {
    let v = Vector3::new(m[(2, 1)] - m[(1, 2)], m[(0, 2)] - m[(2, 0)], m[(1, 0)] - m[(0, 1)]) * 0.5;
    let theta = ((m.trace() - 1.0) * 0.5).clamp(-1.0, 1.0).acos();
    if theta < 1e-6 {
        v
    } else {
        v * (theta / theta.sin())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::rigid;
    use nalgebra::Rotation3;

    /// A smooth hand-held motion (sweeps and turns) with white noise of σ_p mm
    /// and σ_r rad per axis, 20 Hz, seeded.
    fn recording(sigma_p: f64, sigma_r: f64, seed: u64) -> (Vec<Nanos>, Vec<Matrix4<f64>>) {
        let mut gauss = crate::test_gauss::gauss(seed);
        let (mut t, mut p) = (Vec::new(), Vec::new());
        for i in 0..1200 {
            // 20 Hz with 0–2 ms of irregularity in the sampling (exact times).
            let t_i = (i as f64 / 20.0 * 1e9) as Nanos + (i % 3) as Nanos * 1_000_000;
            let s = t_i as f64 * 1e-9;
            // Sweeps of ±30 mm at 0.5 Hz (94 mm/s peak) and slower turns.
            let m = (std::f64::consts::PI * s).sin();
            let x = Vector3::new(30.0 * m, 20.0 * (0.7 * s).sin(), -1000.0 + 5.0 * (0.3 * s).cos());
            let noise_p = Vector3::new(gauss(), gauss(), gauss()) * sigma_p;
            let noise_r = Vector3::new(gauss(), gauss(), gauss()) * sigma_r;
            let r = Rotation3::from_scaled_axis(Vector3::new(0.4 * (0.5 * s).sin(), 0.3 * m, 0.2 * s)) * Rotation3::from_scaled_axis(noise_r);
            t.push(t_i);
            p.push(rigid(r.matrix(), &(x + noise_p)));
        }
        (t, p)
    }

    #[test]
    fn the_noise_of_a_moving_tool_is_found_within_its_sampling_error() {
        // ~1190 windows; the MAD's relative σ is 1.17/√n for a Gaussian, 3.4 % (the residuals of
        // overlapping windows are correlated: ±12 % is 3.5σ of the independent figure). Seeds
        // 1–3 as written; 4–40 checked once: worst of 222 figures 9.7 %.
        for (seed, sp, sr) in [(1u64, 0.15, 0.003), (2, 0.05, 0.001), (3, 0.4, 0.006)] {
            let (t, p) = recording(sp, sr, seed);
            let j = pose_jitter(&t, &p).unwrap();
            for a in 0..3 {
                assert!((j.position_sd_mm[a] / sp - 1.0).abs() < 0.12, "seed {seed} axis {a}: {} for {sp}", j.position_sd_mm[a]);
                assert!((j.orientation_sd_deg[a] / sr.to_degrees() - 1.0).abs() < 0.12, "seed {seed} axis {a}: {}° for {}°", j.orientation_sd_deg[a], sr.to_degrees());
            }
        }
    }

    #[test]
    fn a_gap_is_not_fitted_across_and_outliers_do_not_count() {
        let (mut t, mut p) = recording(0.15, 0.003, 4);
        // Every 50th pose 20 mm off (a wrong marker match), and 2 s missing (an occlusion).
        for i in (0..p.len()).step_by(50) {
            p[i][(0, 3)] += 20.0;
        }
        t.drain(400..440);
        p.drain(400..440);
        let j = pose_jitter(&t, &p).unwrap();
        assert!((j.position_sd_mm[0] / 0.15 - 1.0).abs() < 0.15, "{:?}", j.position_sd_mm);
    }

    #[test]
    fn a_still_tool_of_float32_matrices_has_a_finite_jitter() {
        // A PLUS file's matrices are float32: orthonormal to ~1e-7 only (a still reference marker
        // once gave NaN through acos of a trace just above 3).
        let r = Rotation3::from_scaled_axis(Vector3::new(0.3, -1.1, 0.7));
        let m: Matrix4<f64> = rigid(r.matrix(), &Vector3::new(12.0, -40.0, -1500.0)).map(|v| v as f32 as f64);
        let t: Vec<Nanos> = (0..100).map(|i| i * 20_000_000).collect();
        let j = pose_jitter(&t, &vec![m; 100]).unwrap();
        assert!(j.orientation_sd_deg.iter().chain(&j.position_sd_mm).all(|v| v.is_finite() && *v < 1e-4), "{j:?}");
    }

    #[test]
    fn online_jitter_is_the_offline_one_over_its_memory() {
        // The same windows, the same figure: at each re-estimate the online σ is pose_jitter's
        // over the samples whose windows it holds (no gaps here, so the gap rules agree).
        let (t, p) = recording(0.15, 0.003, 6);
        let mut online = OnlineJitter::new();
        let (mut checked, w) = (0, 2 * HALF_WINDOW + 1);
        for i in 0..t.len() {
            if online.push(t[i], &p[i]) {
                let windows = (i + 2 - w).min(ONLINE_MEMORY);
                let from = i + 1 - (windows + w - 1);
                let offline = pose_jitter(&t[from..=i], &p[from..=i]).unwrap();
                assert_eq!(online.estimate(), Some(&offline), "at sample {i}");
                checked += 1;
            }
        }
        assert!(checked > 40, "{checked} estimates");
        assert_eq!(online.estimate().unwrap().windows, ONLINE_MEMORY);
        // Before ONLINE_MIN_WINDOWS windows there is no figure.
        let mut early = OnlineJitter::new();
        assert!(t[..ONLINE_MIN_WINDOWS + w - 2].iter().zip(&p).all(|(t, p)| !early.push(*t, p)) && early.estimate().is_none());
    }

    #[test]
    fn online_jitter_follows_a_change_skips_gaps_and_ignores_bad_samples() {
        let (t, mut p) = recording(0.1, 0.002, 7);
        // From sample 600 on the tracker is three times noisier (x only: the other axes stay).
        let mut gauss = crate::test_gauss::gauss(70);
        for m in p.iter_mut().skip(600) {
            m[(0, 3)] += 0.2828 * gauss(); // √(0.3² − 0.1²)
        }
        let mut online = OnlineJitter::new();
        for i in 0..600 {
            online.push(t[i], &p[i]);
        }
        let before = online.estimate().unwrap().position_sd_mm;
        assert!((before[0] / 0.1 - 1.0).abs() < 0.15, "{before:?}");
        // A repeated time, a time going back and a NaN pose are ignored.
        assert!(!online.push(t[599], &p[599]) && !online.push(t[10], &p[600]));
        let mut nan = p[600];
        nan[(1, 3)] = f64::NAN;
        assert!(!online.push(t[600], &nan));
        for i in 600..t.len() {
            online.push(t[i], &p[i]);
        }
        let after = online.estimate().unwrap().position_sd_mm;
        assert!((after[0] / 0.3 - 1.0).abs() < 0.15 && (after[1] / 0.1 - 1.0).abs() < 0.15, "{after:?}");
        // A 2 s hole: the windows across it are not fitted (a cubic over an unseen move of
        // 50 mm would read as centimetres of noise).
        let mut online = OnlineJitter::new();
        for i in (0..100).chain(140..240) {
            let mut m = p[i];
            if i >= 140 {
                m[(0, 3)] += 50.0;
            }
            online.push(t[i], &m);
        }
        assert_eq!(online.windows(), 2 * (100 - 2 * HALF_WINDOW));
        assert!(online.estimate().unwrap().position_sd_mm[0] < 0.15, "{:?}", online.estimate());
    }

    #[test]
    fn bad_input_is_named() {
        let (t, mut p) = recording(0.1, 0.002, 5);
        assert!(matches!(pose_jitter(&t[..10], &p[..10]), Err(CalibError::TooFew { .. })));
        assert!(matches!(pose_jitter(&t[..100], &p[..99]), Err(CalibError::LengthMismatch { .. })));
        let mut t2 = t.clone();
        t2[7] = t2[6];
        assert!(matches!(pose_jitter(&t2, &p), Err(CalibError::BadParameter { name: "t_ns", .. })));
        p[3][(1, 1)] = f64::NAN;
        assert!(matches!(pose_jitter(&t, &p), Err(CalibError::NonFinite { index: 3, .. })));
    }
}
