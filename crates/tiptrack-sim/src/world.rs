//! The simulated operating room at one instant: the true instrument (or point), the frames,
//! the distortion field, the occlusions and the ultrasound probe. Sensors look at the world;
//! the ground truth is the world written down.

use nalgebra::Vector3;
use tiptrack_core::Nanos;

use crate::clock::s_to_ns;
use crate::distortion::{Distortion, Metal, PolyField, StaticField};
use crate::field::FieldModel;
use crate::smooth_field::SmoothField;
use crate::frame::{arr3, Pose};
use crate::instrument::InstrumentFrames;
use crate::motion::{min_jerk, InstrumentMotion, InstrumentState, PointTrack};
use crate::rng::Rng;
use crate::scenario::{CoilSlip, DistortionKind, Interval, MotionModel, RandomOcclusions, Scenario, SourceKind};
use crate::probe::Probe;

/// What moves: the instrument, or the linear-Gaussian point.
#[derive(Debug, Clone)]
pub enum Target {
    Instrument(Box<InstrumentMotion>),
    Point(PointTrack),
}

/// True state of the tip at an instant.
#[derive(Debug, Clone, Copy)]
pub struct TipState {
    pub position: Vector3<f64>,
    pub velocity: Vector3<f64>,
    pub instrument: Option<InstrumentState>,
}

#[derive(Debug, Clone)]
pub struct World {
    pub scenario: Scenario,
    pub duration_ns: Nanos,
    pub target: Target,
    pub em_tracker_to_reference: Pose,
    pub reference_to_em_tracker: Pose,
    pub distortion: Distortion,
    /// Optical occlusions of the marker body, sorted [start, end) ns.
    pub occlusions: Vec<[Nanos; 2]>,
    pub probe: Option<Probe>,
    /// The optical tracker's smooth systematic error, in Reference.
    pub optical_systematic: SmoothField,
    /// Occlusions of the ultrasound probe's markers, sorted disjoint [start, end) ns.
    pub probe_occlusions: Vec<[Nanos; 2]>,
    /// EM noise bursts (cautery), sorted disjoint [start, end) ns.
    pub em_bursts: Vec<[Nanos; 2]>,
    /// Cable jerks: coils slipping along the shaft.
    pub slips: Vec<CoilSlip>,
}

impl World {
    /// Build everything that does not depend on when sensors sample. The point target is
    /// attached later (`attach_point`), once every instant it must be known at is known.
    pub fn new(scenario: &Scenario, seed: u64) -> World {
        let duration_ns = s_to_ns(scenario.duration_s);
        let em_cfg = scenario.frames.em_tracker_to_reference;
        let em_tracker_to_reference = Pose::from_translation_euler_deg(em_cfg.translation_mm, em_cfg.rotation_deg);
        let reference_to_em_tracker = em_tracker_to_reference.inverse();

        let (target, centre) = match scenario.motion.model {
            MotionModel::Instrument => {
                let m = InstrumentMotion::new(scenario, seed);
                let c = m.workspace_centre(scenario.motion.depth_mm);
                (Target::Instrument(Box::new(m)), c)
            }
            MotionModel::Point => {
                (Target::Point(PointTrack::new(&scenario.point, vec![], &mut Rng::stream(seed, "point"))), Vector3::from(scenario.point.initial_position_mm))
            }
        };

        let d = &scenario.distortion;
        let static_field = match d.kind {
            DistortionKind::Polynomial => StaticField::Polynomial(PolyField::random(
                &mut Rng::stream(seed, "distortion.static"),
                reference_to_em_tracker.apply(&centre),
                d.static_extent_mm,
                d.static_degree,
                d.static_rms_mm,
            )),
            DistortionKind::Physics => StaticField::Physics(physics_field(scenario, seed, &target, &centre, &reference_to_em_tracker)),
        };
        let distortion = Distortion {
            static_field,
            metal: d.metal.iter().map(|m| Metal::new(m, &centre)).collect(),
            orientation_rad_per_mm: d.orientation_deg_per_mm.to_radians(),
        };

        let o = &scenario.sensors.optical;
        let occlusions = if o.enabled { intervals(&o.occlusions, &o.random_occlusions, seed, "sensors.optical.occlusions", duration_ns) } else { Vec::new() };
        let e = &scenario.sensors.em;
        let em_bursts = if e.enabled { intervals(&e.bursts, &e.random_bursts, seed, "sensors.em.bursts", duration_ns) } else { Vec::new() };
        // Table A: OT systematic error is smooth over the volume (Wiles 2004), RMS over where the
        // markers go.
        let markers: Vec<Vector3<f64>> = match &target {
            Target::Instrument(m) => (0..60)
                .flat_map(|k| {
                    let stylus = m.stylus(s_to_ns((k as f64 + 0.5) / 60.0 * scenario.duration_s));
                    crate::instrument::marker_layout(scenario.instrument.marker_radius_mm).map(|q| stylus.apply(&q))
                })
                .collect(),
            Target::Point(_) => vec![centre],
        };
        let optical_systematic = SmoothField::random(&mut Rng::stream(seed, "sensors.optical.systematic"), &markers, o.systematic_rms_mm);

        let probe = match (&target, scenario.sensors.ultrasound.enabled) {
            (Target::Instrument(m), true) => {
                Some(Probe::new(&scenario.sensors.ultrasound, m, centre, scenario.duration_s, seed))
            }
            _ => None,
        };

        let probe_occlusions = if probe.is_some() {
            intervals(&[], &scenario.sensors.ultrasound.probe_occlusions, seed, "sensors.ultrasound.probe_occlusions", duration_ns)
        } else {
            Vec::new()
        };
        World {
            scenario: scenario.clone(),
            duration_ns,
            target,
            em_tracker_to_reference,
            reference_to_em_tracker,
            distortion,
            occlusions,
            probe,
            optical_systematic,
            probe_occlusions,
            em_bursts,
            slips: e.slips.clone(),
        }
    }

    /// Is the EM tracker inside a noise burst at t?
    pub fn em_burst(&self, t_ns: Nanos) -> bool {
        inside(&self.em_bursts, t_ns)
    }

    /// True poses of EM0, EM1, EM2 at t: the instrument's, each slipped along its own z by the
    /// cable jerks that have happened (minimum jerk over the slip's duration).
    pub fn coil_poses(&self, f: &InstrumentFrames, t_ns: Nanos) -> [Pose; 3] {
        let mut coils = [f.em0, f.em1, f.em2];
        let t = t_ns as f64 * 1e-9;
        for sl in &self.slips {
            if t > sl.at_s {
                let s = sl.shift_mm * min_jerk((t - sl.at_s) / sl.duration_s);
                let c = &mut coils[sl.coil as usize];
                c.t += c.r * Vector3::new(0.0, 0.0, s);
            }
        }
        coils
    }

    /// Sample the point target exactly at `times` (point scenarios only).
    pub fn attach_point(&mut self, times: Vec<Nanos>, seed: u64) {
        if let Target::Point(_) = self.target {
            self.target = Target::Point(PointTrack::new(&self.scenario.point, times, &mut Rng::stream(seed, "point")));
        }
    }

    pub fn instrument(&self) -> Option<&InstrumentMotion> {
        match &self.target {
            Target::Instrument(m) => Some(m),
            Target::Point(_) => None,
        }
    }

    pub fn tip(&self, t_ns: Nanos) -> TipState {
        match &self.target {
            Target::Instrument(m) => {
                let s = m.state(t_ns);
                TipState { position: s.frames.tip.t, velocity: m.tip_velocity(t_ns), instrument: Some(s) }
            }
            Target::Point(p) => {
                let (position, velocity) = p.at(t_ns);
                TipState { position, velocity, instrument: None }
            }
        }
    }

    pub fn occluded(&self, t_ns: Nanos) -> bool {
        inside(&self.occlusions, t_ns)
    }

    /// Field generator origin in Reference.
    pub fn field_generator(&self) -> Vector3<f64> {
        self.em_tracker_to_reference.t
    }

    /// True EM error of a coil with true pose `coil` (CoilToReference) at time t, EmTracker axes:
    /// the position shift (mm) and the rotation error that multiplies its orientation.
    pub fn em_error(&self, coil: &Pose, t_ns: Nanos) -> (Vector3<f64>, nalgebra::Matrix3<f64>) {
        let to_em = &self.reference_to_em_tracker;
        let axis_em = to_em.r * (coil.r * Vector3::z());
        self.distortion.error(&coil.t, &to_em.apply(&coil.t), &axis_em, &to_em.r, &self.field_generator(), t_ns as f64 * 1e-9)
    }

    /// True distortion of a coil's position (reported − true, noise excluded), Reference axes.
    pub fn em_displacement(&self, coil: &Pose, t_ns: Nanos) -> Vector3<f64> {
        self.em_tracker_to_reference.r * self.em_error(coil, t_ns).0
    }

    /// Ground truth at the instants of the truth grid.
    pub fn truth_times(&self) -> Vec<Nanos> {
        let step = 1e9 / self.scenario.truth_rate_hz;
        (0..).map(|k| (k as f64 * step).round() as Nanos).take_while(|&t| t < self.duration_ns).collect()
    }

    pub fn truth(&self, t_ns: Nanos) -> crate::recording::Truth {
        let tip = self.tip(t_ns);
        let mut truth = crate::recording::Truth {
            t_ns,
            tip_mm: arr3(&tip.position),
            tip_velocity_mm_s: arr3(&tip.velocity),
            tip_to_reference: None,
            deflection_deg: None,
            plane_deg: None,
            in_contact: None,
            force_n: None,
            optical_occluded: None,
            metal_present: None,
            em_mm: None,
            em_distortion_mm: None,
            probe_to_reference: None,
            tip_elevation_mm: None,
        };
        if let Some(s) = tip.instrument {
            let f = &s.frames;
            let coils = self.coil_poses(f, t_ns);
            truth.tip_to_reference = Some(f.tip.to_mat4());
            truth.deflection_deg = Some(s.deflection_rad.to_degrees());
            truth.plane_deg = Some(s.plane_rad.to_degrees());
            truth.in_contact = Some(s.force_tip_n.norm() > self.scenario.sensors.force.contact_threshold_n);
            truth.force_n = Some(arr3(&s.force_tip_n));
            truth.optical_occluded = Some(self.occluded(t_ns));
            truth.metal_present = Some(self.distortion.metal_present(t_ns as f64 * 1e-9));
            truth.em_mm = Some(coils.map(|c| arr3(&c.t)));
            truth.em_distortion_mm = Some(coils.map(|c| arr3(&self.em_displacement(&c, t_ns))));
            if let Some(probe) = &self.probe {
                let image = probe.image_to_reference(self.instrument(), t_ns);
                truth.probe_to_reference = Some(probe.probe_to_reference(&image).to_mat4());
                truth.tip_elevation_mm = Some(image.inverse().apply(&f.tip.t).z);
            }
        }
        truth
    }
}

/// The physics static field: the scenario's sources, each moved by this session's jitter, scaled
/// over the instrument's coils (EM0, EM1 and EM2 at 120 instants of the run).
fn physics_field(scenario: &Scenario, seed: u64, target: &Target, centre: &Vector3<f64>, ref_to_em: &Pose) -> FieldModel {
    let d = &scenario.distortion;
    let mut field = FieldModel::new();
    let Target::Instrument(motion) = target else { return field };
    if d.static_rms_mm == 0.0 {
        return field;
    }
    let mut rng = Rng::stream(seed, "distortion.sources");
    let mut shares = Vec::new();
    for src in &d.sources {
        let jitter = rng.normal3(d.source_jitter_mm);
        match src.kind {
            SourceKind::Plane => field.add_plane(&src.name, &(Vector3::from(src.offset_mm) + jitter)),
            SourceKind::Dipole => field.add_dipole(&src.name, &ref_to_em.apply(&(centre + Vector3::from(src.offset_mm) + jitter))),
        }
        shares.push(src.weight);
    }
    // Every coil the instrument carries (EM0 near the handle, EM1, EM2 at the tip) at 120
    // instants: the volume the instrument reaches, not only the tip's path, so that the coils far
    // from the FG, where its field is weakest, are part of the RMS they are held to.
    let n = 120;
    let coils: Vec<(Vector3<f64>, Vector3<f64>)> = (0..n)
        .flat_map(|k| {
            let f = motion.state(s_to_ns((k as f64 + 0.5) / n as f64 * scenario.duration_s)).frames;
            [f.em0, f.em1, f.em2].map(|c| (ref_to_em.apply(&c.t), ref_to_em.r * (c.r * Vector3::z())))
        })
        .collect();
    field.scale_to(&coils, &shares, d.static_rms_mm);
    // Table A's edge figure as a bound: where a coil's 95th percentile over those instants would
    // pass `static_edge_mm` (EM0, far from the FG, is the one that can), the whole field is
    // scaled down (one factor, so it stays a field of the room: continuous, no clamp).
    let worst = (0..3)
        .map(|c| {
            let mut e: Vec<f64> = coils.iter().skip(c).step_by(3).map(|(x, a)| field.error(x, a).0.norm()).collect();
            e.sort_by(f64::total_cmp);
            e[((e.len() - 1) as f64 * 0.95).round() as usize]
        })
        .fold(0.0, f64::max);
    if d.static_edge_mm > 0.0 && worst > d.static_edge_mm {
        field.rescale(d.static_edge_mm / worst);
    }
    field
}

/// Is t inside one of the sorted disjoint intervals? Only the last one starting at or before t
/// can contain it.
pub fn inside(intervals: &[[Nanos; 2]], t_ns: Nanos) -> bool {
    let k = intervals.partition_point(|iv| iv[0] <= t_ns);
    k > 0 && t_ns < intervals[k - 1][1]
}

/// Scripted episodes plus random ones (a Poisson process with log-uniform durations; Table A:
/// occlusion bursts 0.1–2 s), merged and sorted.
pub fn intervals(scripted: &[Interval], r: &RandomOcclusions, seed: u64, stream: &str, duration_ns: Nanos) -> Vec<[Nanos; 2]> {
    let mut out: Vec<[Nanos; 2]> = scripted.iter().map(|iv| [s_to_ns(iv.start_s), s_to_ns(iv.start_s + iv.duration_s)]).collect();
    if r.per_minute > 0.0 {
        let mut rng = Rng::stream(seed, stream);
        let mean_gap = 60.0 / r.per_minute;
        let mut t = rng.exponential(mean_gap);
        while s_to_ns(t) < duration_ns {
            let len = rng.log_range(r.min_s, r.max_s);
            out.push([s_to_ns(t), s_to_ns(t + len)]);
            t += len + rng.exponential(mean_gap);
        }
    }
    out.sort_unstable();
    // Merge overlaps so that the list is disjoint.
    let mut merged: Vec<[Nanos; 2]> = Vec::with_capacity(out.len());
    for iv in out {
        match merged.last_mut() {
            Some(last) if iv[0] <= last[1] => last[1] = last[1].max(iv[1]),
            _ => merged.push(iv),
        }
    }
    merged
}
