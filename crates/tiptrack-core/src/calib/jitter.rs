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
        let w = c - k..=c + k;
        if t_ns[c - k..=c + k].windows(2).any(|p| (p[1] - p[0]) as f64 > max_step) {
            continue;
        }
        // The cubic's design in time relative to the centre (seconds), and the centre's row of
        // the hat matrix H = A (A'A)⁻¹ A': the weights that give the fitted value at the centre.
        let s: Vec<f64> = w.clone().map(|i| (t_ns[i] - t_ns[c]) as f64 * 1e-9).collect();
        let mut ata = Matrix4::<f64>::zeros();
        for &x in &s {
            let a = Vector4::new(1.0, x, x * x, x * x * x);
            ata += a * a.transpose();
        }
        let Some(inv) = ata.try_inverse() else { continue };
        // The centre is at x = 0: its design row is e₁, so its fitted value is e₁'(A'A)⁻¹A'y.
        let weights: Vec<f64> = s.iter().map(|&x| (inv.row(0) * Vector4::new(1.0, x, x * x, x * x * x))[0]).collect();
        let h = weights[k];
        if !(h < 1.0) {
            continue;
        }
        let scale = 1.0 / (1.0 - h).sqrt();
        let r_c = poses[c].fixed_view::<3, 3>(0, 0).into_owned();
        let mut fp = Vector3::zeros();
        let mut fr = Vector3::zeros();
        for (j, i) in w.enumerate() {
            fp += weights[j] * poses[i].fixed_view::<3, 1>(0, 3).into_owned();
            fr += weights[j] * log_so3(&(r_c.transpose() * poses[i].fixed_view::<3, 3>(0, 0)));
        }
        let rp = (poses[c].fixed_view::<3, 1>(0, 3).into_owned() - fp) * scale;
        // The centre's own relative rotation is the identity: its residual is −(fitted value).
        let rr = -fr * scale;
        pos.push(rp.into());
        rot.push(rr.into());
    }
    if pos.len() < 2 * (2 * HALF_WINDOW + 1) {
        return Err(CalibError::TooFew { what: "jitter (windows without a gap)", items: "windows", need: 2 * (2 * HALF_WINDOW + 1), got: pos.len() });
    }
    let robust = |v: &[[f64; 3]], axis: usize| {
        let mut a: Vec<f64> = v.iter().map(|r| r[axis].abs()).collect();
        a.sort_by(f64::total_cmp);
        MAD_TO_SD * a[a.len() / 2]
    };
    let position_sd_mm = [0, 1, 2].map(|a| robust(&pos, a));
    let orientation_sd_deg = [0, 1, 2].map(|a| robust(&rot, a).to_degrees());
    let rms = |v: [f64; 3]| (v.iter().map(|x| x * x).sum::<f64>() / 3.0).sqrt();
    Ok(Jitter { position_rms_sd_mm: rms(position_sd_mm), orientation_rms_sd_deg: rms(orientation_sd_deg), position_sd_mm, orientation_sd_deg, windows: pos.len() })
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
