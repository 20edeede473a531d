//! The true motion as a pure function of time, given the seed.
//!
//! Instrument: the shaft passes through a trocar (fulcrum). Four degrees of freedom (two pivot
//! angles, roll, insertion depth) each follow their own sequence of minimum-jerk moves between
//! random targets, separated by random pauses — the way hands move (Flash & Hogan, 1985). On
//! top: deflection episodes of the flexible tip and tissue-contact episodes, scripted in the
//! scenario or drawn from the seed as non-overlapping Poisson processes.
//!
//! The fulcrum is not fixed: it moves with the patient's breathing (a sinusoid) and with patient
//! shifts (minimum-jerk steps). A contact pushes the tissue in by F/k (the tip advances with it)
//! and its force, not square to the tip, bends the shaft past the fulcrum as a cantilever,
//! w = F·a²(3d − a)/(6EI) at distance a past the fulcrum (d: insertion depth). A deflection is
//! either steered (no force at the tip) or caused by tissue pushing the tip over (force
//! bending_stiffness·θ in the bending plane).
//!
//! Point: the linear-Gaussian target of the `async-linear` scenario, a constant-velocity point
//! driven by continuous white-noise acceleration, sampled exactly at every instant needed.

use nalgebra::{Matrix3, Vector3};
use tiptrack_core::Nanos;

use crate::frame::{axis_angle, rot_x, rot_y, rot_z, Pose};

use crate::instrument::{bending_direction, Geometry, InstrumentFrames};
use crate::rng::Rng;
use crate::scenario::{DeflectionCause, Motion, PointMotion, Scenario};

/// Minimum-jerk profile on τ ∈ [0, 1]: zero velocity and acceleration at both ends.
pub fn min_jerk(tau: f64) -> f64 {
    let t = tau.clamp(0.0, 1.0);
    t * t * t * (10.0 - 15.0 * t + 6.0 * t * t)
}

/// d/dτ of the minimum-jerk profile: 30 τ² (1 − τ)².
pub fn min_jerk_rate(tau: f64) -> f64 {
    if !(0.0..=1.0).contains(&tau) {
        return 0.0;
    }
    30.0 * tau * tau * (1.0 - tau) * (1.0 - tau)
}

/// One minimum-jerk move of a scalar from x0 to x1 over [t0, t1] (seconds).
#[derive(Debug, Clone, Copy)]
struct Move {
    t0: f64,
    t1: f64,
    x0: f64,
    x1: f64,
}

/// A scalar degree of freedom: hold, move, hold, move, ...
#[derive(Debug, Clone)]
pub struct MoveSequence {
    start: f64,
    moves: Vec<Move>,
}

impl MoveSequence {
    /// Random targets in [lo, hi], move durations in `move_s`, pauses in `pause_s`, covering
    /// `[0, duration_s]`.
    pub fn random(rng: &mut Rng, lo: f64, hi: f64, move_s: [f64; 2], pause_s: [f64; 2], duration_s: f64) -> MoveSequence {
        let start = rng.range(lo, hi);
        let mut moves = Vec::new();
        let (mut t, mut x) = (0.0, start);
        while t <= duration_s {
            let t0 = t + rng.range(pause_s[0], pause_s[1]);
            let t1 = t0 + rng.range(move_s[0], move_s[1]);
            let x1 = rng.range(lo, hi);
            moves.push(Move { t0, t1, x0: x, x1 });
            t = t1;
            x = x1;
        }
        MoveSequence { start, moves }
    }

    pub fn at(&self, t: f64) -> f64 {
        // The last move that has started by t.
        let k = self.moves.partition_point(|m| m.t0 <= t);
        if k == 0 {
            return self.start;
        }
        let m = &self.moves[k - 1];
        m.x0 + (m.x1 - m.x0) * min_jerk((t - m.t0) / (m.t1 - m.t0))
    }

    /// Time derivative of `at`.
    pub fn rate(&self, t: f64) -> f64 {
        let k = self.moves.partition_point(|m| m.t0 <= t);
        if k == 0 {
            return 0.0;
        }
        let m = &self.moves[k - 1];
        let span = m.t1 - m.t0;
        (m.x1 - m.x0) * min_jerk_rate((t - m.t0) / span) / span
    }
}

/// A smooth window: rises (minimum jerk) over [rise0, rise1], is 1 until fall0, falls by fall1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Envelope {
    pub rise0: f64,
    pub rise1: f64,
    pub fall0: f64,
    pub fall1: f64,
}

impl Envelope {
    pub fn episode(start: f64, ramp: f64, hold: f64) -> Envelope {
        Envelope { rise0: start, rise1: start + ramp, fall0: start + ramp + hold, fall1: start + 2.0 * ramp + hold }
    }

    pub fn at(&self, t: f64) -> f64 {
        if t <= self.rise0 || t >= self.fall1 {
            0.0
        } else if t < self.rise1 {
            min_jerk((t - self.rise0) / (self.rise1 - self.rise0))
        } else if t <= self.fall0 {
            1.0
        } else {
            1.0 - min_jerk((t - self.fall0) / (self.fall1 - self.fall0))
        }
    }

    /// Time derivative of `at`.
    pub fn rate(&self, t: f64) -> f64 {
        if t <= self.rise0 || t >= self.fall1 {
            0.0
        } else if t < self.rise1 {
            let span = self.rise1 - self.rise0;
            min_jerk_rate((t - self.rise0) / span) / span
        } else if t <= self.fall0 {
            0.0
        } else {
            let span = self.fall1 - self.fall0;
            -min_jerk_rate((t - self.fall0) / span) / span
        }
    }

    pub fn overlaps(&self, other: &Envelope) -> bool {
        self.rise0 < other.fall1 && other.rise0 < self.fall1
    }
}

/// A deflection of the flexible tip: angle (rad) in a plane (rad), with its envelope.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deflection {
    pub envelope: Envelope,
    pub angle_rad: f64,
    pub plane_rad: f64,
    /// Steered by the surgeon: no force at the tip.
    pub steer: bool,
}

/// A tissue contact: force (N) with its envelope, pushing on the tip along `direction` (unit,
/// tip frame; −z tilted by up to `contact_cone_deg`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contact {
    pub envelope: Envelope,
    pub force_n: f64,
    pub direction: Vector3<f64>,
}

/// A patient shift: the fulcrum moves by `by` (mm, Reference) with minimum jerk over [t0, t1].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Shift {
    pub t0: f64,
    pub t1: f64,
    pub by: Vector3<f64>,
}

/// A direction within `cone` (rad) of −z: the surface normal the tip pushes against.
fn contact_direction(rng: &mut Rng, cone: f64) -> Vector3<f64> {
    let tilt = cone * rng.uniform().sqrt();
    let azimuth = rng.range(0.0, std::f64::consts::TAU);
    Vector3::new(tilt.sin() * azimuth.cos(), tilt.sin() * azimuth.sin(), -tilt.cos())
}

/// Non-overlapping random episodes of a Poisson process with `per_minute` events, avoiding the
/// scripted ones. `make` turns a start time into an episode's envelope and payload.
fn random_episodes<T>(
    rng: &mut Rng,
    per_minute: f64,
    duration_s: f64,
    scripted: &[Envelope],
    mut make: impl FnMut(&mut Rng, f64) -> (Envelope, T),
) -> Vec<(Envelope, T)> {
    let mut out = Vec::new();
    if per_minute <= 0.0 {
        return out;
    }
    let mean_gap = 60.0 / per_minute;
    let mut t = rng.exponential(mean_gap);
    while t < duration_s {
        let (env, payload) = make(rng, t);
        if !scripted.iter().any(|s| s.overlaps(&env)) {
            out.push((env, payload));
        }
        t = env.fall1 + rng.exponential(mean_gap);
    }
    out
}

/// A right-handed frame whose z axis is `axis` (the trocar frame).
pub fn frame_with_z(axis: &Vector3<f64>) -> Matrix3<f64> {
    let z = axis.normalize();
    let helper = if z.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let x = (helper - z * helper.dot(&z)).normalize();
    let y = z.cross(&x);
    Matrix3::from_columns(&[x, y, z])
}

/// The instrument's true motion.
#[derive(Debug, Clone)]
pub struct InstrumentMotion {
    pub geometry: Geometry,
    pub fulcrum: Vector3<f64>,
    pub trocar: Matrix3<f64>,
    pivot_a: MoveSequence,
    pivot_b: MoveSequence,
    roll: MoveSequence,
    depth: MoveSequence,
    pub deflections: Vec<Deflection>,
    pub contacts: Vec<Contact>,
    pub shifts: Vec<Shift>,
    stiffness_n_per_rad: f64,
    preload_n: f64,
    preload_lead_s: f64,
    tissue_n_per_mm: f64,
    rigidity_n_mm2: f64,
    breathing_mm: Vector3<f64>,
    breathing_rad_s: f64,
    breathing_phase: f64,
}

/// Everything true about the instrument at one instant.
#[derive(Debug, Clone, Copy)]
pub struct InstrumentState {
    pub frames: InstrumentFrames,
    pub deflection_rad: f64,
    pub plane_rad: f64,
    /// Force on the tip in the tip frame, N.
    pub force_tip_n: Vector3<f64>,
}

impl InstrumentMotion {
    pub fn new(scenario: &Scenario, seed: u64) -> InstrumentMotion {
        let m: &Motion = &scenario.motion;
        let run = scenario.duration_s;
        let pivot = m.pivot_deg.to_radians();
        let roll = m.roll_deg.to_radians();
        let seq = |name: &str, lo: f64, hi: f64| MoveSequence::random(&mut Rng::stream(seed, name), lo, hi, m.move_s, m.pause_s, run);

        let scripted_deflections: Vec<Deflection> = m
            .deflections
            .iter()
            .map(|d| Deflection {
                envelope: Envelope::episode(d.start_s, d.ramp_s, d.hold_s),
                angle_rad: d.angle_deg.to_radians(),
                plane_rad: d.plane_deg.to_radians(),
                steer: d.cause == DeflectionCause::Steer,
            })
            .collect();
        let taken: Vec<Envelope> = scripted_deflections.iter().map(|d| d.envelope).collect();
        let rd = &m.random_deflections;
        let mut deflections = scripted_deflections.clone();
        deflections.extend(
            random_episodes(&mut Rng::stream(seed, "motion.deflections"), rd.per_minute, run, &taken, |r, t| {
                let env = Envelope::episode(t, r.range(rd.ramp_s[0], rd.ramp_s[1]), r.range(rd.hold_s[0], rd.hold_s[1]));
                let sign = if r.uniform() < 0.5 { -1.0 } else { 1.0 };
                let angle = sign * r.range(rd.angle_deg[0], rd.angle_deg[1]).to_radians();
                let plane = r.range(0.0, std::f64::consts::TAU);
                (env, (angle, plane, r.uniform() < rd.steer_fraction))
            })
            .into_iter()
            .map(|(envelope, (angle_rad, plane_rad, steer))| Deflection { envelope, angle_rad, plane_rad, steer }),
        );
        deflections.sort_by(|a, b| a.envelope.rise0.total_cmp(&b.envelope.rise0));

        let cone = m.contact_cone_deg.to_radians();
        let mut directions = Rng::stream(seed, "motion.contact_directions");
        let mut contacts: Vec<Contact> = m
            .contacts
            .iter()
            .map(|c| Contact { envelope: Envelope::episode(c.start_s, c.ramp_s, c.hold_s), force_n: c.force_n, direction: contact_direction(&mut directions, cone) })
            .collect();
        let taken: Vec<Envelope> = contacts.iter().map(|c| c.envelope).collect();
        let rc = &m.random_contacts;
        contacts.extend(
            random_episodes(&mut Rng::stream(seed, "motion.contacts"), rc.per_minute, run, &taken, |r, t| {
                let env = Envelope::episode(t, r.range(rc.ramp_s[0], rc.ramp_s[1]), r.range(rc.hold_s[0], rc.hold_s[1]));
                (env, r.range(rc.force_n[0], rc.force_n[1]))
            })
            .into_iter()
            .map(|(envelope, force_n)| Contact { envelope, force_n, direction: contact_direction(&mut directions, cone) }),
        );

        let ps = &m.patient_shifts;
        let shifts = random_episodes(&mut Rng::stream(seed, "motion.patient_shifts"), ps.per_minute, run, &[], |r, t| {
            let span = r.range(ps.duration_s[0], ps.duration_s[1]);
            let by = r.normal3(1.0).normalize() * r.range(ps.size_mm[0], ps.size_mm[1]);
            (Envelope { rise0: t, rise1: t + span, fall0: t + span, fall1: t + span }, by)
        })
        .into_iter()
        .map(|(e, by)| Shift { t0: e.rise0, t1: e.rise1, by })
        .collect();
        let b = &m.breathing;
        let breathing_phase = Rng::stream(seed, "motion.breathing").range(0.0, std::f64::consts::TAU);

        InstrumentMotion {
            geometry: Geometry::new(&scenario.instrument),
            fulcrum: Vector3::from(m.fulcrum_mm),
            trocar: frame_with_z(&Vector3::from(m.trocar_axis)),
            pivot_a: seq("motion.pivot_a", -pivot, pivot),
            pivot_b: seq("motion.pivot_b", -pivot, pivot),
            roll: seq("motion.roll", -roll, roll),
            depth: seq("motion.depth", m.depth_mm[0], m.depth_mm[1]),
            deflections,
            contacts,
            shifts,
            stiffness_n_per_rad: scenario.instrument.bending_stiffness_n_per_rad,
            preload_n: scenario.instrument.preload_n,
            preload_lead_s: scenario.instrument.preload_lead_s,
            tissue_n_per_mm: scenario.instrument.tissue_stiffness_n_per_mm,
            rigidity_n_mm2: scenario.instrument.shaft_rigidity_n_mm2,
            breathing_mm: Vector3::from(b.direction).normalize() * b.amplitude_mm,
            breathing_rad_s: std::f64::consts::TAU * b.frequency_hz,
            breathing_phase,
        }
    }

    /// The fulcrum at t: rest position + breathing + the patient shifts so far.
    pub fn fulcrum_at(&self, t: f64) -> Vector3<f64> {
        let breathing = self.breathing_mm * (self.breathing_rad_s * t + self.breathing_phase).sin();
        let shifts: Vector3<f64> = self.shifts.iter().filter(|s| t > s.t0).map(|s| s.by * min_jerk((t - s.t0) / (s.t1 - s.t0))).sum();
        self.fulcrum + breathing + shifts
    }

    /// d/dt of `fulcrum_at`.
    pub fn fulcrum_velocity(&self, t: f64) -> Vector3<f64> {
        let breathing = self.breathing_mm * (self.breathing_rad_s * (self.breathing_rad_s * t + self.breathing_phase).cos());
        let shifts: Vector3<f64> =
            self.shifts.iter().filter(|s| t > s.t0 && t < s.t1).map(|s| s.by * (min_jerk_rate((t - s.t0) / (s.t1 - s.t0)) / (s.t1 - s.t0))).sum();
        breathing + shifts
    }

    /// Insertion depth: the hand's, plus the push F/k of the contacts into the tissue.
    fn depth_at(&self, t: f64) -> f64 {
        self.depth.at(t) + self.contacts.iter().map(|c| c.force_n * c.envelope.at(t)).sum::<f64>() / self.tissue_n_per_mm
    }

    fn depth_rate(&self, t: f64) -> f64 {
        self.depth.rate(t) + self.contacts.iter().map(|c| c.force_n * c.envelope.rate(t)).sum::<f64>() / self.tissue_n_per_mm
    }

    /// Centre of the tip workspace: the tip on the trocar axis at mid depth.
    pub fn workspace_centre(&self, depth_mm: [f64; 2]) -> Vector3<f64> {
        let d = 0.5 * (depth_mm[0] + depth_mm[1]) + self.geometry.flexible_length_mm;
        self.fulcrum + self.trocar * Vector3::new(0.0, 0.0, d)
    }

    /// ShaftToReference: pivot about the fulcrum, roll about the shaft, insertion along it.
    pub fn shaft_pose(&self, t: f64) -> Pose {
        let r = self.trocar * rot_x(self.pivot_a.at(t)) * rot_y(self.pivot_b.at(t)) * rot_z(self.roll.at(t));
        let axis = r * Vector3::z();
        let rigid_end = self.fulcrum_at(t) + axis * self.depth_at(t);
        Pose::new(r, rigid_end - axis * self.geometry.rigid_length_mm)
    }

    /// Deflection angle and plane (rad). Between episodes the plane keeps its last value.
    pub fn deflection(&self, t: f64) -> (f64, f64) {
        let k = self.deflections.partition_point(|d| d.envelope.rise0 <= t);
        if k == 0 {
            return (0.0, self.deflections.first().map_or(0.0, |d| d.plane_rad));
        }
        let d = &self.deflections[k - 1];
        (d.angle_rad * d.envelope.at(t), d.plane_rad)
    }

    /// Preload force (N) before each deflection (only when the scenario asks for it: an oracle).
    pub fn preload_force(&self, t: f64) -> f64 {
        if self.preload_n == 0.0 {
            return 0.0;
        }
        let preload: f64 = self
            .deflections
            .iter()
            .map(|d| {
                let e = d.envelope;
                Envelope { rise0: e.rise0 - self.preload_lead_s, rise1: e.rise0, fall0: e.fall0, fall1: e.fall1 }.at(t)
            })
            .fold(0.0, f64::max);
        self.preload_n * preload
    }

    /// The tip position alone (for velocities by differences and for the following probe).
    pub fn tip_position(&self, t_ns: Nanos) -> Vector3<f64> {
        self.state(t_ns).frames.tip.t
    }

    /// The tip without the shaft's elastic bend.
    fn rigid_tip_position(&self, t: f64) -> Vector3<f64> {
        let shaft = self.shaft_pose(t);
        let (theta, phi) = self.deflection(t);
        let g = &self.geometry;
        shaft.compose(&g.rigid_end()).apply(&g.arc_pose(g.flexible_length_mm, theta, phi).t)
    }

    /// Deflection rate dθ/dt (rad/s); the plane is constant within an episode.
    pub fn deflection_rate(&self, t: f64) -> f64 {
        let k = self.deflections.partition_point(|d| d.envelope.rise0 <= t);
        if k == 0 {
            return 0.0;
        }
        let d = &self.deflections[k - 1];
        d.angle_rad * d.envelope.rate(t)
    }

    /// Tip velocity (mm/s), differentiated analytically through the chain
    /// tip = F + d·u + R·a(θ),  R = T·Rx(α)·Ry(β)·Rz(γ),  u = R·e_z, a = tip relative to the rigid end
    /// in shaft axes:  v = ḋ u + (d Ṙ e_z) + Ṙ a + R (∂a/∂θ) θ̇.
    pub fn tip_velocity(&self, t_ns: Nanos) -> Vector3<f64> {
        let t = t_ns as f64 * 1e-9;
        let (a, b, c) = (self.pivot_a.at(t), self.pivot_b.at(t), self.roll.at(t));
        let (da, db, dc) = (self.pivot_a.rate(t), self.pivot_b.rate(t), self.roll.rate(t));
        let (rx, ry, rz) = (rot_x(a), rot_y(b), rot_z(c));
        // dR/dα = R(α)·[e]×, so each factor's derivative is the factor times a generator.
        let gen = |axis: Vector3<f64>| nalgebra::Matrix3::new(0.0, -axis.z, axis.y, axis.z, 0.0, -axis.x, -axis.y, axis.x, 0.0);
        let r = self.trocar * rx * ry * rz;
        let r_dot = self.trocar * (rx * gen(Vector3::x()) * da * ry * rz + rx * ry * gen(Vector3::y()) * db * rz + rx * ry * rz * gen(Vector3::z()) * dc);
        let (theta, phi) = self.deflection(t);
        let g = &self.geometry;
        let arc = g.arc_pose(g.flexible_length_mm, theta, phi).t;
        let d = self.depth_at(t);
        let dd = self.depth_rate(t);
        let axis = r * Vector3::z();
        let axis_dot = r_dot * Vector3::z();
        let rigid = self.fulcrum_velocity(t) + axis * dd + axis_dot * d + r_dot * arc + r * (g.arc_tip_d_theta(theta, phi) * self.deflection_rate(t));
        // The elastic bend of the shaft is sub-mm and slow: its rate by a central difference,
        // only while a force acts (most of the time none does).
        let h = 500_000; // 0.5 ms
        if self.force_tip(t_ns - h) == Vector3::zeros() && self.force_tip(t_ns + h) == Vector3::zeros() {
            return rigid;
        }
        let bend = |tn: Nanos| self.tip_position(tn) - self.rigid_tip_position(tn as f64 * 1e-9);
        rigid + (bend(t_ns + h) - bend(t_ns - h)) / (2.0 * h as f64 * 1e-9)
    }

    /// StylusToReference alone (what the optical tracker looks at).
    pub fn stylus(&self, t_ns: Nanos) -> Pose {
        self.shaft_pose(t_ns as f64 * 1e-9).compose(&self.geometry.stylus_to_shaft)
    }

    /// Force on the tip in the tip frame (N): each contact pushes along its surface normal; a
    /// deflection caused by tissue pushes the tip over in its bending plane in proportion to the
    /// bend (a linear spring); a steered deflection feels nothing. Depends only on the episodes,
    /// not on where the shaft is.
    pub fn force_tip(&self, t_ns: Nanos) -> Vector3<f64> {
        let t = t_ns as f64 * 1e-9;
        let (theta, phi) = self.deflection(t);
        let contacts: Vector3<f64> = self.contacts.iter().map(|c| c.direction * (c.force_n * c.envelope.at(t))).sum();
        let mut f = contacts - Vector3::z() * self.preload_force(t);
        if !self.steered(t) {
            let bend = axis_angle(&Vector3::new(-phi.sin(), phi.cos(), 0.0), theta);
            f += bend.transpose() * bending_direction(phi) * (self.stiffness_n_per_rad * theta);
        }
        f
    }

    /// Is the deflection under way at t a steered one?
    fn steered(&self, t: f64) -> bool {
        let k = self.deflections.partition_point(|d| d.envelope.rise0 <= t);
        k > 0 && self.deflections[k - 1].steer
    }

    pub fn state(&self, t_ns: Nanos) -> InstrumentState {
        let t = t_ns as f64 * 1e-9;
        let shaft = self.shaft_pose(t);
        let (theta, phi) = self.deflection(t);
        let mut frames = self.geometry.frames(&shaft, theta, phi);
        let force_tip_n = self.force_tip(t_ns);
        let force_ref = frames.tip.r * force_tip_n;
        self.bend_shaft(&mut frames, self.depth_at(t), &force_ref);
        InstrumentState { frames, deflection_rad: theta, plane_rad: phi, force_tip_n }
    }

    /// The part of the rigid shaft past the fulcrum is a cantilever of length d under the lateral
    /// part of the tip force F: at a past the fulcrum it moves by F a²(3d − a)/(6EI) and turns by
    /// F a(2d − a)/(2EI) (Euler–Bernoulli); what is beyond the rigid end moves with it.
    fn bend_shaft(&self, f: &mut InstrumentFrames, depth: f64, force_ref: &Vector3<f64>) {
        let axis = f.shaft.r * Vector3::z();
        let lateral = force_ref - axis * axis.dot(force_ref);
        if lateral.norm_squared() == 0.0 {
            return;
        }
        let ei = self.rigidity_n_mm2;
        let deflect = |a: f64| lateral * (a * a * (3.0 * depth - a) / (6.0 * ei));
        let turn = |a: f64| axis.cross(&lateral) * (a * (2.0 * depth - a) / (2.0 * ei));
        let fulcrum_s = self.geometry.rigid_length_mm - depth;
        let em1_a = self.geometry.em1_mm - fulcrum_s;
        if em1_a > 0.0 {
            let (w, phi) = (deflect(em1_a), turn(em1_a));
            f.em1 = Pose::new(crate::frame::rotation_vector(&phi) * f.em1.r, f.em1.t + w);
        }
        let (w, phi) = (deflect(depth), turn(depth));
        let r = crate::frame::rotation_vector(&phi);
        let end = f.shaft.apply(&Vector3::new(0.0, 0.0, self.geometry.rigid_length_mm));
        for p in [&mut f.em2, &mut f.tip] {
            *p = Pose::new(r * p.r, end + w + r * (p.t - end));
        }
    }
}

/// The exactly sampled linear-Gaussian point: state (position, velocity) at a sorted set of times.
#[derive(Debug, Clone)]
pub struct PointTrack {
    times: Vec<Nanos>,
    states: Vec<(Vector3<f64>, Vector3<f64>)>,
}

impl PointTrack {
    /// Sample the CV + white-noise-acceleration process exactly at `times` (any order, repeats
    /// allowed). Between consecutive instants, per axis,
    ///   x' = F x + w,  F = [1 dt; 0 1],  Q = q [dt³/3  dt²/2; dt²/2  dt],
    /// with w drawn through the Cholesky factor of Q (Bar-Shalom, Li & Kirubarajan 2001, §6.2).
    pub fn new(cfg: &PointMotion, mut times: Vec<Nanos>, rng: &mut Rng) -> PointTrack {
        times.push(0);
        times.sort_unstable();
        times.dedup();
        let q = cfg.q_mm2_s3;
        let mut p = Vector3::from(cfg.initial_position_mm);
        let mut v = Vector3::from(cfg.initial_velocity_mm_s);
        let mut states = Vec::with_capacity(times.len());
        let mut last = times[0];
        for &t in &times {
            let dt = (t - last) as f64 * 1e-9;
            if dt > 0.0 {
                // Cholesky of Q: l11 = √(q dt³/3), l21 = (√3/2)√(q dt), l22 = ½√(q dt).
                let l11 = (q * dt * dt * dt / 3.0).sqrt();
                let l21 = 0.5 * 3f64.sqrt() * (q * dt).sqrt();
                let l22 = 0.5 * (q * dt).sqrt();
                let z1 = Vector3::new(rng.normal(), rng.normal(), rng.normal());
                let z2 = Vector3::new(rng.normal(), rng.normal(), rng.normal());
                p += v * dt + z1 * l11;
                v += z1 * l21 + z2 * l22;
            }
            states.push((p, v));
            last = t;
        }
        PointTrack { times, states }
    }

    /// Position and velocity at an instant given to `new`.
    pub fn at(&self, t: Nanos) -> (Vector3<f64>, Vector3<f64>) {
        match self.times.binary_search(&t) {
            Ok(k) => self.states[k],
            Err(_) => panic!("PointTrack asked for t = {t} ns, which was not sampled"),
        }
    }
}


#[cfg(test)]
mod tests {
    use super::*;
    use crate::clock::s_to_ns;

    #[test]
    fn min_jerk_is_smooth_at_both_ends() {
        assert_eq!(min_jerk(0.0), 0.0);
        assert_eq!(min_jerk(1.0), 1.0);
        assert!((min_jerk(0.5) - 0.5).abs() < 1e-12);
        let h = 1e-6;
        assert!((min_jerk(h) - min_jerk(0.0)) / h < 1e-9);
    }

    #[test]
    fn analytic_tip_velocity_matches_differences() {
        let mut s = Scenario::builtin("deflection").unwrap();
        s.motion.random_deflections.per_minute = 0.0;
        let m = InstrumentMotion::new(&s, 3);
        let h = 1_000; // 1 µs
        for k in 0..600 {
            let t = k * 100_000_000 + 12_345;
            let numeric = (m.tip_position(t + h) - m.tip_position(t - h)) / (2.0 * h as f64 * 1e-9);
            let analytic = m.tip_velocity(t);
            assert!((numeric - analytic).norm() < 1e-3 * (1.0 + analytic.norm()), "t = {t}: {numeric} vs {analytic}");
        }
    }

    #[test]
    fn envelope_shape() {
        let e = Envelope::episode(1.0, 0.5, 2.0);
        assert_eq!(e.at(0.9), 0.0);
        assert_eq!(e.at(2.0), 1.0);
        assert_eq!(e.at(4.1), 0.0);
        assert!((e.at(1.25) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn tip_speed_is_realistic() {
        let s = Scenario::builtin("nominal").unwrap();
        let m = InstrumentMotion::new(&s, 11);
        let dt = 0.01;
        let (mut sum, mut peak, mut n) = (0.0f64, 0.0f64, 0);
        let mut prev = m.state(0).frames.tip.t;
        for k in 1..(60.0 / dt) as i64 {
            let p = m.state(s_to_ns(k as f64 * dt)).frames.tip.t;
            let v = (p - prev).norm() / dt;
            sum += v;
            peak = peak.max(v);
            n += 1;
            prev = p;
        }
        let mean = sum / n as f64;
        // Table A: mean 1–5 cm/s, peaks 10–30 cm/s (rarely more).
        assert!((10.0..=50.0).contains(&mean), "mean tip speed {mean} mm/s");
        assert!((100.0..=450.0).contains(&peak), "peak tip speed {peak} mm/s");
    }
}
