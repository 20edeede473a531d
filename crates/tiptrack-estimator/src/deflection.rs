//! Deflection as state (method `tiptrack`, issue 12): the bend vector u = θ (cos φ, sin φ) of the
//! flexible segment, found from the tip coil (EM2, position and axis) against the rigid shaft's
//! pose, in a two-mode IMM (Bar-Shalom, Li & Kirubarajan 2001, §11.6.6; kinematics and Jacobians:
//! `tiptrack_core::em_distortion::bend`, Webster & Jones 2010).
//!
//! State per mode x = [u; u̇] (rad, rad/s), the segment's base frame at the end of the rigid shaft
//! (z along the shaft towards the straight tip). Modes:
//! - straight: u is Gauss–Markov towards 0 (τ_s, stationary σ_s: what calibration leaves of a
//!   straight tip), u̇ = 0;
//! - bending: u, u̇ constant velocity with white acceleration (PSD q_b) — a steered or pushed bend.
//!
//! p(Δt) = expm(ΛΔt) from the modes' mean sojourn times. The measurement is the coil's position
//! (corrected by the distortion map, its covariance added) and axis, h(u) = bend kinematics of the
//! coil at arc s_c (bend (s_c/L) u), against the base pose, whose 6×6 covariance enters
//! R_eff = R + J_pose Σ_pose J_pose' (estimate_bend's model). Each mode updates by an iterated EKF;
//! μ_j ∝ Λ_j c̄_j. Between coil samples the base pose is the optical tool's, interpolated to the
//! coil's time; while the optical tool is not seen, the shaft coil nearest the tip (corrected by
//! the map) carries the base.
//!
//! What it gives the method: at an optical frame, the tip through the bend, p = f(base, û), with
//! Cov = J_pose Σ_pose J_pose' + J_u P_u J_u' (shaft pose and bend; the bend's error is treated as
//! independent of that frame's, which it nearly is: û rests on the coil's axis). With u = 0 and
//! P_u → 0 this is the rigid tip and its covariance exactly (test).
//!
//! A force sensor's reading would be evidence on the mode only when it reads contact (a steered
//! bend has no force); the estimator has no force input yet, so the mode rests on the coil alone.

use std::collections::VecDeque;

use nalgebra::{Matrix2, Matrix3, Matrix4, Matrix6, Rotation3, SMatrix, Vector2, Vector3, Vector4, Vector6};
use serde::Serialize;
use tiptrack_core::em_distortion::bend::theta_phi;
use tiptrack_core::em_distortion::outliers::nis_threshold;
use tiptrack_core::em_distortion::{estimate_bend, skew, tip_kinematics, AxisMeasurement, BendSegment, Pose};
use tiptrack_core::filters::ModeTransition;
use tiptrack_core::time::seconds;
use tiptrack_core::Nanos;

use crate::config::{FlexibleSegment, Mat4};
use crate::geometry::{lever_covariance, rotation_of, translation_of, Geometry};

/// Straight mode: u relaxes to 0 over τ_s with stationary σ_s (what calibration leaves of a
/// straight tip: the base axis from two pivot points ~0.3 mm apart over 30 mm, the coil's axis
/// registration ~0.2°: ≈ 0.02 rad).
const STRAIGHT_SD_RAD: f64 = 0.03;
const STRAIGHT_TAU_S: f64 = 0.5;
/// Bending mode: white angular acceleration PSD, rad²/s³ (a 90° bend over 0.5–2 s peaks at
/// 2–36 rad/s² for a minimum-jerk ramp: σ_a ≈ 3 rad/s² over ~1 s). The bend rate's mean decays
/// over τ_v (a bend is a ramp, not a spin): what is extrapolated over a gap stays bounded.
const BENDING_Q: f64 = 10.0;
const BENDING_RATE_TAU_S: f64 = 0.5;
/// Beyond this σ of u (rad) the bend is not known: the optical tip is not given through it, and
/// the next coil sample against the shaft finds u afresh (estimate_bend from the chord).
const LOST_SD_RAD: f64 = 0.3;
/// What is known of a bend not seen: 0 ± this per component (rad; bends of up to 90°, most of the
/// time none). The optical tip through an unknown bend is the rigid one with this uncertainty.
const UNKNOWN_SD_RAD: f64 = 0.6;
/// A bend past 180° is not one of this segment's: the state is found afresh.
const MAX_THETA_RAD: f64 = std::f64::consts::PI;
/// Mean sojourn times (s): a tip straight for tens of seconds, a bend held for seconds.
const SOJOURN_S: [f64; 2] = [20.0, 5.0];
const PRIOR_BENDING: f64 = 0.05;
/// The coil's axis beyond its datasheet noise: a distorted field turns the measured axis too
/// (~0.1° per mm of displacement), and the EM registration's rotation (~0.2°).
pub(crate) const AXIS_ALLOWANCE_DEG: f64 = 0.3;
/// Gate on the bending mode's innovation (χ²(6) at this probability), and the rejections in a
/// row after which the coil is taken anyway (the segment really moved).
const GATE_PROBABILITY: f64 = 0.9999;
const REACQUIRE_AFTER: u32 = 3;
/// Optical poses kept to interpolate the base to a coil's time (EM arrives later than optical).
const MAX_POSES: usize = 32;
/// Longest optical gap interpolated over, and how far past the last pose the base is extrapolated.
const MAX_GAP_NS: Nanos = 100_000_000;
const MAX_EXTRAPOLATE_NS: Nanos = 60_000_000;
/// Unmodelled hand acceleration over an extrapolation (mm/s², rad/s²).
const HAND_ACCEL: f64 = 2000.0;
const HAND_ANGULAR_ACCEL: f64 = 20.0;
/// Frames over which BaseToCoil is averaged, and the fewest before the coil may stand in.
const COIL_FRAMES: u32 = 400;
const COIL_FRAMES_MIN: u32 = 40;
/// Iterations of the iterated EKF (the kinematics are mildly nonlinear over one step).
const ITERATIONS: usize = 3;

/// What the deflection state knows (in the method's status).
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct DeflectionStatus {
    /// Total bend θ and its plane φ (degrees, base frame), with σ_θ.
    pub theta_deg: f64,
    pub phi_deg: f64,
    pub theta_sd_deg: f64,
    /// Probability of the bending mode.
    pub p_bending: f64,
    /// Coil samples that updated the bend, gated out, or had no shaft pose to be compared with.
    pub updates: u64,
    pub rejected: u64,
    pub without_base: u64,
}

#[derive(Clone, Copy)]
struct Mode {
    x: Vector4<f64>,
    p: Matrix4<f64>,
}

/// A shaft pose (BaseToReference) with its 6×6 covariance on [δ (body rotation); t].
#[derive(Clone, Copy, Debug)]
pub(crate) struct Base {
    pub pose: Pose,
    pub cov: Matrix6<f64>,
}

pub(crate) struct Deflection {
    tip: BendSegment,
    /// Arc length of the coil and s_c / L.
    coil: BendSegment,
    coil_ratio: f64,
    /// BaseToTool: the base frame in the optical tool's frame.
    base_in_tool: Pose,
    optical: Geometry,
    /// σ² of the coil's axis per component (rad²).
    axis_var: f64,
    transition: ModeTransition,
    modes: [Mode; 2],
    mu: [f64; 2],
    t: Option<Nanos>,
    /// Optical tool poses (ToolToReference) on the reference clock.
    poses: VecDeque<(Nanos, Pose)>,
    /// The shaft coil's pose (CoilToReference, corrected) → the base: BaseToCoil learned while the
    /// optical tool is seen (mean over the first frames), and the latest coil base.
    coil_to_base: Option<(Pose, u32)>,
    coil_base: Option<(Nanos, Base)>,
    gate: f64,
    consecutive_rejections: u32,
    updates: u64,
    rejected: u64,
    without_base: u64,
}

fn mat_pose(m: &Mat4) -> Pose {
    Pose::new(rotation_of(m), translation_of(m))
}

/// A frame whose z is `z` (any x, y completing it).
fn frame_with_z(z: &Vector3<f64>) -> nalgebra::Matrix3<f64> {
    let z = z.normalize();
    let helper = if z.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let x = (helper - z * z.dot(&helper)).normalize();
    nalgebra::Matrix3::from_columns(&[x, z.cross(&x), z])
}

/// The tip's axis through the bend ([`Deflection::tip_axis`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct TipAxis {
    pub axis: Vector3<f64>,
    pub cov: Matrix3<f64>,
    /// The straight tip's axis (the base's z) and the optical tool's rotation, both in Reference.
    pub straight: Vector3<f64>,
    pub tool_rotation: Matrix3<f64>,
}

fn log_so3(r: &Matrix3<f64>) -> Vector3<f64> {
    Rotation3::from_matrix_unchecked(*r).scaled_axis()
}

impl Deflection {
    /// `tip_in_tool`: the straight tip in the optical tool's frame (the optical sensor's
    /// tip_offset_mm), which sets the base frame's z; `optical`: the optical sensor's geometry
    /// (its to_reference and noise figures); `coil_orientation_deg`: the coil's datasheet σ.
    pub(crate) fn new(f: &FlexibleSegment, tip_in_tool: [f64; 3], optical: &Geometry, coil_orientation_deg: f64) -> Self {
        let base = Vector3::from(f.base_mm);
        let r_b = frame_with_z(&match f.axis_from_mm {
            Some(a) => base - Vector3::from(a),
            None => Vector3::from(tip_in_tool) - base,
        });
        let straight = Mode { x: Vector4::zeros(), p: Matrix4::from_diagonal(&Vector4::new(1.0, 1.0, 0.0, 0.0)) * STRAIGHT_SD_RAD.powi(2) };
        let bending = Mode { x: Vector4::zeros(), p: Matrix4::from_diagonal(&Vector4::new(1.0, 1.0, 1.0, 1.0)) * STRAIGHT_SD_RAD.powi(2) };
        Deflection {
            tip: BendSegment { length: f.length_mm, tip_offset: f.tip_beyond_mm },
            coil: BendSegment { length: f.coil_arc(), tip_offset: 0.0 },
            coil_ratio: f.coil_arc() / f.length_mm,
            base_in_tool: Pose::new(r_b, base),
            optical: optical.clone(),
            axis_var: axis_var(coil_orientation_deg),
            transition: ModeTransition::from_sojourn_times(&SOJOURN_S).expect("positive sojourn times"),
            modes: [straight, bending],
            mu: [1.0 - PRIOR_BENDING, PRIOR_BENDING],
            t: None,
            poses: VecDeque::new(),
            coil_to_base: None,
            coil_base: None,
            gate: nis_threshold(6, GATE_PROBABILITY),
            consecutive_rejections: 0,
            updates: 0,
            rejected: 0,
            without_base: 0,
        }
    }

    /// The shaft's base (BaseToReference) from an optical tool pose (ToolToTracker as received),
    /// with the covariance of the tool's noise figures: an orientation error δθ (σ_θ² I, world)
    /// about the tool's origin moves the base by δθ × l (l the lever to it) and turns it by
    /// δ = R_base' δθ; a position error σ_n² I. So Σ_δδ = σ_θ² I, Σ_tt = σ_n² I + σ_θ²(|l|² I − l l'),
    /// Σ_δt = σ_θ² R_base' [l]×.
    pub(crate) fn optical_base(&self, matrix: &Mat4) -> Base {
        let (r_ref, t_ref) = self.optical.to_reference();
        let tool = mat_pose(matrix);
        let tool_ref = Pose::new(r_ref * tool.r, r_ref * tool.t + t_ref);
        self.base_of_tool(&tool_ref)
    }

    fn base_of_tool(&self, tool_ref: &Pose) -> Base {
        let pose = Pose::new(tool_ref.r * self.base_in_tool.r, tool_ref.apply(&self.base_in_tool.t));
        let l = tool_ref.r * self.base_in_tool.t;
        let (var_t, var_n) = (self.optical.orientation_var(), self.optical.noise_var());
        let mut cov = Matrix6::zeros();
        cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() * var_t));
        cov.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * var_n + lever_covariance(&l, var_t)));
        let cross = pose.r.transpose() * skew(&l) * var_t;
        cov.fixed_view_mut::<3, 3>(0, 3).copy_from(&cross);
        cov.fixed_view_mut::<3, 3>(3, 0).copy_from(&cross.transpose());
        Base { pose, cov }
    }

    /// An optical tool pose at `t_ns` (reference clock), kept to place the base at a coil's time.
    pub(crate) fn on_optical(&mut self, t_ns: Nanos, matrix: &Mat4) {
        if self.poses.back().is_some_and(|(t, _)| *t >= t_ns) {
            return;
        }
        let (r_ref, t_ref) = self.optical.to_reference();
        let tool = mat_pose(matrix);
        self.poses.push_back((t_ns, Pose::new(r_ref * tool.r, r_ref * tool.t + t_ref)));
        if self.poses.len() > MAX_POSES {
            self.poses.pop_front();
        }
    }

    /// A pose of the shaft coil nearest the tip at `t_ns`: `p` its position corrected for the
    /// distortion with covariance `r_pos`, `r` its orientation (Reference), `orientation_var` its σ²
    /// (rad²). While the optical tool is seen, BaseToCoil is learned (a running mean of
    /// R_c' R_b and R_c'(t_b − p) over the first COIL_FRAMES); once learned, the coil gives the
    /// base whenever the optical tool is not seen: R_b = R_c R_cb, t_b = p + R_c o, with
    /// Σ_δδ = σ_θ² I, Σ_tt = r_pos + σ_θ²(|R_c o|² I − ·), Σ_δt as for the optical tool.
    pub(crate) fn on_shaft_coil(&mut self, t_ns: Nanos, p: &Vector3<f64>, r: &Matrix3<f64>, r_pos: &Matrix3<f64>, orientation_var: f64) {
        if let Some(opt) = self.optical_base_at(t_ns) {
            let rel = Pose::new(r.transpose() * opt.pose.r, r.transpose() * (opt.pose.t - p));
            self.coil_to_base = match self.coil_to_base {
                None => Some((rel, 1)),
                Some((m, n)) if n < COIL_FRAMES => {
                    let w = 1.0 / (n + 1) as f64;
                    let dr = log_so3(&(m.r.transpose() * rel.r)) * w;
                    Some((Pose::new(m.r * Rotation3::new(dr).into_inner(), m.t + (rel.t - m.t) * w), n + 1))
                }
                keep => keep,
            };
        }
        let Some((cb, n)) = self.coil_to_base else { return };
        if n < COIL_FRAMES_MIN {
            return;
        }
        let pose = Pose::new(r * cb.r, p + r * cb.t);
        let l = r * cb.t;
        let mut cov = Matrix6::zeros();
        cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&(Matrix3::identity() * orientation_var));
        cov.fixed_view_mut::<3, 3>(3, 3).copy_from(&(r_pos + lever_covariance(&l, orientation_var)));
        let cross = pose.r.transpose() * skew(&l) * orientation_var;
        cov.fixed_view_mut::<3, 3>(0, 3).copy_from(&cross);
        cov.fixed_view_mut::<3, 3>(3, 0).copy_from(&cross.transpose());
        self.coil_base = Some((t_ns, Base { pose, cov }));
    }

    /// The base at `t_ns`: the optical tool's ([`Self::optical_base_at`]), else the shaft coil's
    /// (within MAX_EXTRAPOLATE_NS, the hand's acceleration added), else `None`.
    pub(crate) fn base_at(&self, t_ns: Nanos) -> Option<Base> {
        self.optical_base_at(t_ns).or_else(|| {
            let (t, mut b) = self.coil_base?;
            let dt = seconds((t_ns - t).abs());
            if (t_ns - t).abs() > MAX_EXTRAPOLATE_NS {
                return None;
            }
            inflate(&mut b, dt);
            Some(b)
        })
    }

    /// The base at `t_ns` from the optical poses around it (interpolated; extrapolated a little
    /// past the last one, with the hand's unmodelled acceleration added), or `None` (not seen).
    fn optical_base_at(&self, t_ns: Nanos) -> Option<Base> {
        let k = self.poses.partition_point(|(t, _)| *t <= t_ns);
        let (a, b, extra) = match (k.checked_sub(1).map(|i| self.poses[i]), self.poses.get(k).copied()) {
            (Some(a), Some(b)) if b.0 - a.0 <= MAX_GAP_NS => (a, b, 0.0),
            (Some(a), None) if t_ns - a.0 <= MAX_EXTRAPOLATE_NS => match k.checked_sub(2).map(|i| self.poses[i]) {
                Some(p) if a.0 - p.0 <= MAX_GAP_NS => (p, a, seconds(t_ns - a.0)),
                _ => (a, a, seconds(t_ns - a.0)),
            },
            _ => return None,
        };
        let w = if b.0 > a.0 { (t_ns - a.0) as f64 / (b.0 - a.0) as f64 } else { 0.0 };
        let dr = log_so3(&(a.1.r.transpose() * b.1.r));
        let tool = Pose::new(a.1.r * Rotation3::new(dr * w).into_inner(), a.1.t + (b.1.t - a.1.t) * w);
        let mut base = self.base_of_tool(&tool);
        inflate(&mut base, extra);
        Some(base)
    }

    fn predicted_modes(&self, t_ns: Nanos) -> ([Mode; 2], [f64; 2]) {
        let dt_ns = self.t.map_or(0, |t| t_ns - t);
        if dt_ns <= 0 {
            return (self.modes, self.mu);
        }
        let dt = seconds(dt_ns);
        let p = self.transition.probabilities(dt_ns);
        let cbar = [p[(0, 0)] * self.mu[0] + p[(1, 0)] * self.mu[1], p[(0, 1)] * self.mu[0] + p[(1, 1)] * self.mu[1]];
        let mut out = self.modes;
        for j in 0..2 {
            // Mixing: x^{0j} = Σ_i μ_{i|j} x^i, P^{0j} = Σ_i μ_{i|j} [P^i + (x^i − x^{0j})(·)'].
            let w = [p[(0, j)] * self.mu[0] / cbar[j].max(f64::MIN_POSITIVE), p[(1, j)] * self.mu[1] / cbar[j].max(f64::MIN_POSITIVE)];
            let x0 = self.modes[0].x * w[0] + self.modes[1].x * w[1];
            let mut p0 = Matrix4::zeros();
            for i in 0..2 {
                let d = self.modes[i].x - x0;
                p0 += (self.modes[i].p + d * d.transpose()) * w[i];
            }
            let (f, q) = model(j, dt);
            out[j] = Mode { x: f * x0, p: f * p0 * f.transpose() + q };
        }
        let s = cbar[0] + cbar[1];
        (out, [cbar[0] / s, cbar[1] / s])
    }

    /// û and Cov(û) at `t_ns` (predicted, moment-matched over the modes; not stored).
    pub(crate) fn bend_at(&self, t_ns: Nanos) -> (Vector2<f64>, Matrix2<f64>, f64) {
        let (modes, mu) = self.predicted_modes(t_ns);
        let u = modes[0].x.xy() * mu[0] + modes[1].x.xy() * mu[1];
        let mut p = Matrix2::zeros();
        for (m, w) in modes.iter().zip(mu) {
            let d = m.x.xy() - u;
            p += (m.p.fixed_view::<2, 2>(0, 0) + d * d.transpose()) * w;
        }
        (u, p, mu[1])
    }

    /// The tip through the bend at an optical frame (`matrix`, ToolToTracker, at `t_ns`):
    /// p = f(base, û), Cov = J_pose Σ_pose J_pose' + J_u P_u J_u'.
    /// While the bend is not known (lost in a gap: σ_u > LOST_SD_RAD, e.g. no tip coil sample
    /// reaches the estimator), the bend last seen with at most the uncertainty of an unknown bend
    /// (UNKNOWN_SD_RAD). Before the first coil sample the prior holds: the tool is taken up straight.
    pub(crate) fn tip(&self, t_ns: Nanos, matrix: &Mat4) -> (Vector3<f64>, Matrix3<f64>) {
        let base = self.optical_base(matrix);
        // The bend last seen is still the best guess while lost; its uncertainty at most an unknown bend's.
        let (u, pu) = self.known_bend(t_ns);
        let k = tip_kinematics(&base.pose, &self.tip, &u);
        let cov = k.dp_dpose * base.cov * k.dp_dpose.transpose() + k.dp_du * pu * k.dp_du.transpose();
        (k.p, 0.5 * (cov + cov.transpose()))
    }

    /// The optical tool's white noise as now measured (estimator.rs: its jitter found online).
    pub(crate) fn set_optical_noise(&mut self, g: &Geometry) {
        self.optical.set_white_from(g);
    }

    /// The tip's axis (unit, Reference) at `t_ns` through the bend, with its covariance
    /// Cov(a) = A_pose Σ_pose A_pose' + A_u P_u A_u' (rad², in the plane across a), and the
    /// straight tip's axis and the optical tool's rotation (ToolToReference) of the same base:
    /// from the optical tool's poses around `t_ns`, else the shaft coil's; `None` without either.
    /// A bend not known (lost) is the last one seen with at most an unknown bend's uncertainty.
    /// `tool`: the optical tool's rotation (ToolToReference) and its covariance (rad², Reference)
    /// as the orientation track has it at `t_ns` (orientation.rs), which then turns the base in
    /// place of the poses' own.
    pub(crate) fn tip_axis(&self, t_ns: Nanos, tool: Option<(&Matrix3<f64>, &Matrix3<f64>)>) -> Option<TipAxis> {
        // Without a base pose the orientation track's rotation alone turns it (the axis does
        // not depend on the base's position).
        let mut base = match (self.base_at(t_ns), tool) {
            (Some(b), _) => b,
            (None, Some(_)) => Base { pose: Pose::new(Matrix3::identity(), Vector3::zeros()), cov: Matrix6::identity() },
            (None, None) => return None,
        };
        if let Some((r_tool, cov)) = tool {
            base.pose = Pose::new(r_tool * self.base_in_tool.r, base.pose.t);
            // The base's rotation error is body-frame (δ = R_base' δθ); the axis does not depend
            // on the base's position, whose cross terms are left out.
            let body = base.pose.r.transpose() * cov * base.pose.r;
            base.cov.fixed_view_mut::<3, 3>(0, 0).copy_from(&body);
            base.cov.fixed_view_mut::<3, 3>(0, 3).fill(0.0);
            base.cov.fixed_view_mut::<3, 3>(3, 0).fill(0.0);
        }
        let (u, pu) = self.known_bend(t_ns);
        let k = tip_kinematics(&base.pose, &self.tip, &u);
        let cov = k.da_dpose * base.cov * k.da_dpose.transpose() + k.da_du * pu * k.da_du.transpose();
        Some(TipAxis {
            axis: k.a,
            cov: 0.5 * (cov + cov.transpose()),
            straight: base.pose.r * Vector3::z(),
            tool_rotation: base.pose.r * self.base_in_tool.r.transpose(),
        })
    }

    /// û and its covariance for giving the tip: the estimate, or, while the bend is lost, the bend
    /// last seen (0 past half a turn) with at most an unknown bend's uncertainty.
    fn known_bend(&self, t_ns: Nanos) -> (Vector2<f64>, Matrix2<f64>) {
        let (mut u, mut pu, _) = self.bend_at(t_ns);
        if lost(&pu) {
            if !(u.norm() < MAX_THETA_RAD) {
                u = Vector2::zeros();
            }
            let largest = pu.symmetric_eigenvalues().max();
            if largest > UNKNOWN_SD_RAD.powi(2) {
                pu *= UNKNOWN_SD_RAD.powi(2) / largest;
            }
        }
        (u, pu)
    }

    /// A tip-coil sample at `t_ns`: its position `z` (corrected for the distortion, covariance
    /// `r_pos` with the correction's) and axis (unit, Reference), against the shaft `base` at that
    /// time (`None`: not seen; the bend is then only predicted). Returns whether it updated.
    pub(crate) fn on_coil(&mut self, t_ns: Nanos, base: Option<Base>, z: &Vector3<f64>, r_pos: &Matrix3<f64>, axis: Option<&Vector3<f64>>) -> bool {
        if self.t.is_some_and(|t| t_ns <= t) || !z.iter().all(|v| v.is_finite()) {
            return false;
        }
        let Some(base) = base else {
            self.without_base += 1;
            return false;
        };
        let (mut modes, cbar) = self.predicted_modes(t_ns);
        let (_, pu, _) = self.bend_at(t_ns);
        let fresh = self.t.is_none() || lost(&pu);
        if fresh {
            // Found afresh from this sample alone (Gauss–Newton from the chord), rate unknown.
            let axis_m = axis.map(|a| AxisMeasurement { a: *a, sigma: self.axis_var.sqrt() });
            let coil = BendSegment { length: self.coil.length, tip_offset: 0.0 };
            let Some(e) = estimate_bend(&base.pose, &base.cov, &coil, z, r_pos, axis_m.as_ref(), None) else { return false };
            let u = e.u / self.coil_ratio;
            if !(u.norm() < MAX_THETA_RAD) {
                return false;
            }
            let mut p = Matrix4::zeros();
            p.fixed_view_mut::<2, 2>(0, 0).copy_from(&(e.cov_u / self.coil_ratio.powi(2) + Matrix2::identity() * 1e-6));
            p[(2, 2)] = 1.0;
            p[(3, 3)] = 1.0;
            let m = Mode { x: Vector4::new(u.x, u.y, 0.0, 0.0), p };
            modes = [m, m];
        }
        let mut r = Matrix6::identity();
        r.fixed_view_mut::<3, 3>(0, 0).copy_from(r_pos);
        let zz = match axis {
            Some(a) => {
                r.fixed_view_mut::<3, 3>(3, 3).copy_from(&(Matrix3::identity() * self.axis_var));
                Vector6::new(z.x, z.y, z.z, a.x, a.y, a.z)
            }
            None => Vector6::new(z.x, z.y, z.z, 0.0, 0.0, 0.0),
        };
        let mut post = modes;
        let mut loglik = [0.0; 2];
        let mut nis = [0.0; 2];
        for j in 0..2 {
            let Some((m, ll, n)) = self.iekf(&modes[j], &base, &zz, &r, axis.is_some()) else { return false };
            post[j] = m;
            loglik[j] = ll;
            nis[j] = n;
        }
        if post.iter().any(|m| !(m.x.xy().norm() < MAX_THETA_RAD)) {
            self.rejected += 1;
            return false;
        }
        if !fresh && nis[0].min(nis[1]) > self.gate && self.consecutive_rejections < REACQUIRE_AFTER {
            self.consecutive_rejections += 1;
            self.rejected += 1;
            return false;
        }
        self.consecutive_rejections = 0;
        // μ_j ∝ Λ_j c̄_j, in the log domain.
        let lw = [cbar[0].ln() + loglik[0], cbar[1].ln() + loglik[1]];
        let lmax = lw[0].max(lw[1]);
        if !lmax.is_finite() {
            return false;
        }
        let w = [(lw[0] - lmax).exp(), (lw[1] - lmax).exp()];
        self.mu = [w[0] / (w[0] + w[1]), w[1] / (w[0] + w[1])];
        self.modes = post;
        self.t = Some(t_ns);
        self.updates += 1;
        true
    }

    /// The coil's predicted measurement h(u), its Jacobian on the state and R_eff.
    fn measure(&self, x: &Vector4<f64>, base: &Base, r: &Matrix6<f64>, with_axis: bool) -> (Vector6<f64>, SMatrix<f64, 6, 4>, Matrix6<f64>) {
        let k = tip_kinematics(&base.pose, &self.coil, &(x.xy() * self.coil_ratio));
        let mut h = Vector6::zeros();
        let mut jh = SMatrix::<f64, 6, 4>::zeros();
        let mut jpose = SMatrix::<f64, 6, 6>::zeros();
        h.fixed_rows_mut::<3>(0).copy_from(&k.p);
        jh.fixed_view_mut::<3, 2>(0, 0).copy_from(&(k.dp_du * self.coil_ratio));
        jpose.fixed_view_mut::<3, 6>(0, 0).copy_from(&k.dp_dpose);
        if with_axis {
            h.fixed_rows_mut::<3>(3).copy_from(&k.a);
            jh.fixed_view_mut::<3, 2>(3, 0).copy_from(&(k.da_du * self.coil_ratio));
            jpose.fixed_view_mut::<3, 6>(3, 0).copy_from(&k.da_dpose);
        }
        (h, jh, r + jpose * base.cov * jpose.transpose())
    }

    /// One mode's iterated EKF update: the posterior, the log-likelihood and NIS of the innovation
    /// at the prediction.
    fn iekf(&self, prior: &Mode, base: &Base, z: &Vector6<f64>, r: &Matrix6<f64>, with_axis: bool) -> Option<(Mode, f64, f64)> {
        let mut x = prior.x;
        let mut first = None;
        let mut gain = SMatrix::<f64, 4, 6>::zeros();
        let mut jh = SMatrix::<f64, 6, 4>::zeros();
        let mut r_eff = *r;
        for _ in 0..ITERATIONS {
            let (h, j, re) = self.measure(&x, base, r, with_axis);
            let s = j * prior.p * j.transpose() + re;
            let s = 0.5 * (s + s.transpose());
            let chol = nalgebra::Cholesky::new(s)?;
            // Gauss–Newton step of the MAP problem: ν_i = z − h(x_i) − H_i (x⁻ − x_i).
            let nu = z - h - j * (prior.x - x);
            if first.is_none() {
                let nis = nu.dot(&chol.solve(&nu));
                let m = if with_axis { 6.0 } else { 3.0 };
                let logdet: f64 = 2.0 * chol.l().diagonal().iter().map(|d| d.ln()).sum::<f64>();
                // The three unused rows (no axis) are identical for both modes: their terms cancel.
                first = Some((-0.5 * (nis + logdet + m * (2.0 * std::f64::consts::PI).ln()), nis));
            }
            gain = prior.p * j.transpose() * chol.inverse();
            x = prior.x + gain * nu;
            jh = j;
            r_eff = re;
        }
        let ikh = Matrix4::identity() - gain * jh;
        let p = ikh * prior.p * ikh.transpose() + gain * r_eff * gain.transpose();
        let (ll, nis) = first?;
        Some((Mode { x, p: 0.5 * (p + p.transpose()) }, ll, nis))
    }

    pub(crate) fn status(&self) -> DeflectionStatus {
        let t = self.t.unwrap_or(0);
        let (u, p, p_bending) = self.bend_at(t);
        let (theta, phi, sd) = match theta_phi(&u, &p) {
            Some((th, ph, c)) => (th, ph, c[(0, 0)].max(0.0).sqrt()),
            None => (0.0, 0.0, p.trace().max(0.0).sqrt()),
        };
        DeflectionStatus {
            theta_deg: theta.to_degrees(),
            phi_deg: phi.to_degrees(),
            theta_sd_deg: sd.to_degrees(),
            p_bending,
            updates: self.updates,
            rejected: self.rejected,
            without_base: self.without_base,
        }
    }
}

/// σ² (rad²) of an EM coil's axis per component: its datasheet σ and the allowance.
pub(crate) fn axis_var(datasheet_deg: f64) -> f64 {
    (datasheet_deg.powi(2) + AXIS_ALLOWANCE_DEG.powi(2)) * 1f64.to_radians().powi(2)
}

/// The hand's unmodelled acceleration over `dt` s of extrapolation added to a base's covariance.
fn inflate(b: &mut Base, dt: f64) {
    let dp = 0.5 * HAND_ACCEL * dt * dt;
    let dth = 0.5 * HAND_ANGULAR_ACCEL * dt * dt;
    for i in 0..3 {
        b.cov[(i, i)] += dth * dth;
        b.cov[(i + 3, i + 3)] += dp * dp;
    }
}

/// The bend's share of the tip's white-acceleration PSD (mm²/s³ per axis): the tip moves with the
/// segment by ∂p/∂u u̇, |∂p/∂u| = L/2 + d at u = 0 (bend.rs: A = L f + d g, f(0) = ½, g(0) = 1),
/// and the bending mode's u has PSD q_b. The fusion center has one motion model: this enters it
/// weighted by the bending mode's probability, decided per block of time as the q is
/// (em_correction.rs `decide_bend`; the patent's "maneuvering model" once deflected, \[0039\]).
/// Carried at all times instead, it made the stated covariance about twice the error's
/// (ANEES 1.1–1.8 in every room; docs/results.md, session 19).
pub(crate) fn tip_process_noise(f: &FlexibleSegment) -> f64 {
    (0.5 * f.length_mm + f.tip_beyond_mm).powi(2) * BENDING_Q
}

fn lost(pu: &Matrix2<f64>) -> bool {
    !(pu.trace() < 2.0 * LOST_SD_RAD * LOST_SD_RAD)
}

/// F and Q of mode j over dt (module docs).
fn model(j: usize, dt: f64) -> (Matrix4<f64>, Matrix4<f64>) {
    let mut f = Matrix4::zeros();
    let mut q = Matrix4::zeros();
    if j == 0 {
        let a = (-dt / STRAIGHT_TAU_S).exp();
        for i in 0..2 {
            f[(i, i)] = a;
            q[(i, i)] = STRAIGHT_SD_RAD.powi(2) * (1.0 - a * a);
            // u̇ is 0 in this mode (a tiny variance keeps the mixing well conditioned).
            q[(i + 2, i + 2)] = 1e-8;
        }
    } else {
        let decay = (-dt / BENDING_RATE_TAU_S).exp();
        for i in 0..2 {
            f[(i, i)] = 1.0;
            f[(i, i + 2)] = BENDING_RATE_TAU_S * (1.0 - decay);
            f[(i + 2, i + 2)] = decay;
            q[(i, i)] = BENDING_Q * dt.powi(3) / 3.0;
            q[(i, i + 2)] = BENDING_Q * dt.powi(2) / 2.0;
            q[(i + 2, i)] = BENDING_Q * dt.powi(2) / 2.0;
            q[(i + 2, i + 2)] = BENDING_Q * dt;
        }
    }
    (f, q)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SensorConfig, SensorKind};
    use tiptrack_core::em_distortion::exp_so3;
    use tiptrack_core::stats::average_chi2_band;

    use crate::test_normal::Normal;

    const BASE: [f64; 3] = [0.0, -45.0, 310.0];
    const L: f64 = 30.0;

    fn optical() -> SensorConfig {
        let mut s = SensorConfig::new("optical", "StylusToTracker", SensorKind::Optical);
        s.tip_offset_mm = [BASE[0], BASE[1], BASE[2] + L];
        s
    }

    fn deflection(coil_arc: f64) -> (Deflection, Geometry) {
        let o = optical();
        let g = o.geometry();
        let f = FlexibleSegment { base_mm: BASE, length_mm: L, tip_beyond_mm: 0.0, coil_arc_mm: Some(coil_arc), axis_from_mm: None };
        (Deflection::new(&f, o.tip_offset_mm, &g, 0.2), g)
    }

    fn mat(p: &Pose) -> Mat4 {
        let mut m = crate::config::IDENTITY;
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = p.r[(i, j)];
            }
            m[i][3] = p.t[i];
        }
        m
    }

    /// The shaft pose of the tool at time s: turning and moving, as a hand does.
    fn tool_at(s: f64) -> Pose {
        Pose::new(exp_so3(&Vector3::new(0.3 + 0.2 * s, -0.5, 0.9 + 0.1 * s)), Vector3::new(10.0 + 20.0 * s, -30.0, -1500.0 + 5.0 * s))
    }

    #[test]
    fn straight_tip_and_its_covariance_are_the_rigid_ones() {
        // u = 0: the tip through the segment is the optical sensor's tip, and J_pose Σ_pose J_pose'
        // is exactly the rigid covariance (σ_n² I + σ_θ²(|l|² I − l l') over the whole lever).
        let (d, g) = deflection(L);
        let m = mat(&tool_at(0.0));
        let base = d.optical_base(&m);
        let k = tip_kinematics(&base.pose, &d.tip, &Vector2::zeros());
        let (rigid, rotation) = g.tip(&m);
        assert!((k.p - rigid).norm() < 1e-9, "{} vs {rigid}", k.p);
        let cov = k.dp_dpose * base.cov * k.dp_dpose.transpose();
        assert!((cov - g.covariance(&rotation)).abs().max() < 1e-12, "{cov} vs {}", g.covariance(&rotation));
        // Before any coil sample the prior holds (straight, σ_s): the tip is the rigid one.
        let (p, c) = d.tip(0, &m);
        assert!((p - rigid).norm() < 1e-9 && c.trace() > cov.trace());
    }

    #[test]
    fn coil_jacobian_on_the_state_matches_central_differences() {
        // The coil inside the arc (s_c < L) bends by (s_c / L) u: its Jacobian carries the ratio.
        let (d, _) = deflection(22.0);
        let base = d.optical_base(&mat(&tool_at(0.3)));
        let r = Matrix6::identity();
        for x in [Vector4::zeros(), Vector4::new(0.4, -0.9, 0.0, 0.0), Vector4::new(-1.2, 0.3, 0.0, 0.0)] {
            let (_, j, _) = d.measure(&x, &base, &r, true);
            for c in 0..2 {
                let mut e = Vector4::zeros();
                e[c] = 1e-6;
                let fd = (d.measure(&(x + e), &base, &r, true).0 - d.measure(&(x - e), &base, &r, true).0) / 2e-6;
                assert!((fd - j.column(c)).norm() < 1e-6, "x {x:?} column {c}: {fd:?} vs {:?}", j.column(c));
            }
            assert!(j.columns(2, 2).iter().all(|v| *v == 0.0), "the rate does not enter the measurement");
        }
    }

    /// A steered bend in free space (no force: the mode rests on the coil alone): 0 → 70° over
    /// 1 s, held 2 s, the shaft moving. Coil samples at 40 Hz with the noise the filter assumes.
    /// Over M runs, the NEES of û at the end of the hold is in its χ²(2) band, the bending mode is
    /// found, and the tip through the bend is within its covariance.
    #[test]
    fn a_steered_bend_is_tracked_with_nees_in_band() {
        let m_runs = 200;
        let (lo, hi) = average_chi2_band(m_runs, 2, 0.95);
        let (mut nees_u, mut nees_tip, mut refused) = (0.0, 0.0, 0u64);
        let (theta_end, phi) = (70f64.to_radians(), 2.0);
        let u_at = |s: f64| {
            let w = ((s - 0.5) / 1.0).clamp(0.0, 1.0);
            crate::deflection::tests::bend(theta_end * (10.0 * w.powi(3) - 15.0 * w.powi(4) + 6.0 * w.powi(5)), phi)
        };
        for run in 0..m_runs {
            let (mut d, g) = deflection(L);
            let mut n = Normal(0x9e37_79b9_7f4a_7c15 ^ (run as u64 + 1) * 0x1000_0001);
            let sd_n = g.noise_var().sqrt();
            let sd_o = g.orientation_var().sqrt();
            let t_end = 3.5;
            let mut mu_bending_hold = 1.0f64;
            for k in 0..=(t_end * 40.0) as u64 {
                // An optical frame at each coil sample's time: the base's covariance is then exactly
                // one frame's (between frames the interpolation averages two: conservative).
                let s = k as f64 / 40.0;
                let t_ns = (s * 1e9) as Nanos;
                let truth = tool_at(s);
                let noisy = Pose::new(exp_so3(&n.vec3(sd_o)) * truth.r, truth.t + n.vec3(sd_n));
                d.on_optical(t_ns, &mat(&noisy));
                let base_true = Pose::new(truth.r * d.base_in_tool.r, truth.apply(&d.base_in_tool.t));
                let kc = tip_kinematics(&base_true, &d.coil, &(u_at(s) * d.coil_ratio));
                let r_pos = Matrix3::identity() * 0.5f64.powi(2);
                let z = kc.p + n.vec3(0.5);
                let a = kc.a + n.vec3(d.axis_var.sqrt());
                let base = d.base_at(t_ns);
                refused += u64::from(!d.on_coil(t_ns, base, &z, &r_pos, Some(&a)));
                if s > 2.0 {
                    mu_bending_hold = mu_bending_hold.min(d.mu[1]);
                }
            }
            assert!(mu_bending_hold > 0.9, "run {run}: bending mode {mu_bending_hold} while the bend is held");
            let t_ns = (t_end * 1e9) as Nanos;
            let (u, p, _) = d.bend_at(t_ns);
            let e = u - u_at(t_end);
            nees_u += e.dot(&(p.try_inverse().unwrap() * e));
            // The tip through the bend at a (noise-free) optical frame, against the true tip.
            let truth = tool_at(t_end);
            let (tip, c) = d.tip(t_ns, &mat(&truth));
            let base_true = Pose::new(truth.r * d.base_in_tool.r, truth.apply(&d.base_in_tool.t));
            let et = tip - tip_kinematics(&base_true, &d.tip, &u_at(t_end)).p;
            nees_tip += et.dot(&(c.try_inverse().unwrap() * et)) / 3.0 * 2.0;
        }
        let (anees_u, anees_tip) = (nees_u / m_runs as f64, nees_tip / m_runs as f64);
        eprintln!("bend û ANEES {anees_u:.3}, tip (scaled to 2 dof) {anees_tip:.3}, band [{lo:.3}, {hi:.3}]; {refused} refused");
        // The gate at χ²(6) 0.9999 refuses 1 consistent sample in 10⁴ (~3 of these 28 200).
        assert!(refused <= 10, "{refused} consistent coil samples refused");
        assert!(anees_u > lo && anees_u < hi, "û ANEES {anees_u} not in [{lo}, {hi}]");
        // The frame's own error is absent (noise-free pose): the tip may only be conservative.
        assert!(anees_tip < hi, "tip ANEES {anees_tip} above {hi}");
    }

    fn bend(theta: f64, phi: f64) -> Vector2<f64> {
        Vector2::new(theta * phi.cos(), theta * phi.sin())
    }

    #[test]
    fn a_bend_lost_in_a_gap_is_found_again_from_one_coil_sample() {
        let (mut d, _) = deflection(L);
        let truth = tool_at(0.0);
        let u_true = bend(1.0, -0.7);
        let base_true = Pose::new(truth.r * d.base_in_tool.r, truth.apply(&d.base_in_tool.t));
        let kc = tip_kinematics(&base_true, &d.coil, &u_true);
        let coil = |d: &mut Deflection, t: Nanos| {
            d.on_optical(t, &mat(&truth));
            let b = d.base_at(t);
            d.on_coil(t, b, &kc.p, &(Matrix3::identity() * 0.25), Some(&kc.a))
        };
        assert!(coil(&mut d, 0));
        assert!((d.bend_at(0).0 - u_true).norm() < 0.01, "found from the first sample: {:?}", d.bend_at(0).0);
        // 3 s without the shaft seen: the bend is lost, its uncertainty that of an unknown bend.
        assert!(!d.on_coil(1_000_000_000, None, &kc.p, &(Matrix3::identity() * 0.25), Some(&kc.a)));
        let t = 3_000_000_000;
        let (_, c) = d.tip(t, &mat(&truth));
        let (_, c0) = d.tip(0, &mat(&truth));
        assert!(c.trace() > 10.0 * c0.trace() && c.trace() < (L * UNKNOWN_SD_RAD).powi(2) * 3.0, "{c}");
        assert_eq!(d.status().without_base, 1);
        assert!(coil(&mut d, t));
        assert!((d.bend_at(t).0 - u_true).norm() < 0.01, "found again: {:?}", d.bend_at(t).0);
    }
}
