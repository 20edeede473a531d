//! The simulated operating room at one instant: the true instrument (or point), the frames,
//! the distortion field, the occlusions and the ultrasound probe. Sensors look at the world;
//! the ground truth is the world written down.

use nalgebra::Vector3;
use tiptrack_core::Nanos;

use crate::clock::s_to_ns;
use crate::distortion::{Distortion, Metal, PolyField};
use crate::frame::{arr3, Pose};
use crate::motion::{InstrumentMotion, InstrumentState, PointTrack};
use crate::rng::Rng;
use crate::scenario::{MotionModel, Scenario};
use crate::sensors::ultrasound::Probe;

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
    pub optical_systematic: PolyField,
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
        let static_field = PolyField::random(
            &mut Rng::stream(seed, "distortion.static"),
            reference_to_em_tracker.apply(&centre),
            d.static_extent_mm,
            d.static_degree,
            d.static_rms_mm,
        );
        let distortion = Distortion {
            static_field,
            metal: d.metal.iter().map(|m| Metal::new(m, &centre)).collect(),
            orientation_rad_per_mm: d.orientation_deg_per_mm.to_radians(),
        };

        let o = &scenario.sensors.optical;
        let occlusions = if o.enabled { occlusion_intervals(scenario, seed, duration_ns) } else { Vec::new() };
        // Table A: OT systematic error is smooth over the volume (Wiles 2004); degree 2 over a
        // 300 mm cube is gentle enough to look like a calibration residual.
        let optical_systematic = PolyField::random(&mut Rng::stream(seed, "sensors.optical.systematic"), centre, 150.0, 2, o.systematic_rms_mm);

        let probe = match (&target, scenario.sensors.ultrasound.enabled) {
            (Target::Instrument(m), true) => {
                Some(Probe::new(&scenario.sensors.ultrasound, m, centre, &mut Rng::stream(seed, "sensors.ultrasound.calibration")))
            }
            _ => None,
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
        }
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
        // Disjoint sorted intervals: only the last one starting at or before t can contain it.
        let k = self.occlusions.partition_point(|iv| iv[0] <= t_ns);
        k > 0 && t_ns < self.occlusions[k - 1][1]
    }

    /// Field generator origin in Reference.
    pub fn field_generator(&self) -> Vector3<f64> {
        self.em_tracker_to_reference.t
    }

    /// True distortion (Reference axes) at a point in Reference at time t.
    pub fn em_displacement(&self, p_ref: &Vector3<f64>, t_ns: Nanos) -> Vector3<f64> {
        let p_em = self.reference_to_em_tracker.apply(p_ref);
        self.distortion.displacement(p_ref, &p_em, &self.em_tracker_to_reference.r, &self.field_generator(), t_ns as f64 * 1e-9)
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
            let coils = [f.em0.t, f.em1.t, f.em2.t];
            truth.tip_to_reference = Some(f.tip.to_mat4());
            truth.deflection_deg = Some(s.deflection_rad.to_degrees());
            truth.plane_deg = Some(s.plane_rad.to_degrees());
            truth.in_contact = Some(s.force_tip_n.norm() > self.scenario.sensors.force.contact_threshold_n);
            truth.force_n = Some(arr3(&s.force_tip_n));
            truth.optical_occluded = Some(self.occluded(t_ns));
            truth.metal_present = Some(self.distortion.metal_present(t_ns as f64 * 1e-9));
            truth.em_mm = Some(coils.map(|c| arr3(&c)));
            truth.em_distortion_mm = Some(coils.map(|c| arr3(&self.em_displacement(&c, t_ns))));
            if let Some(probe) = &self.probe {
                let image = probe.image_to_reference(self, t_ns);
                truth.probe_to_reference = Some(probe.probe_to_reference(&image).to_mat4());
                truth.tip_elevation_mm = Some(image.inverse().apply(&f.tip.t).z);
            }
        }
        truth
    }
}

/// Scripted occlusions plus random bursts (Table A: 0.1–2 s), merged and sorted.
fn occlusion_intervals(scenario: &Scenario, seed: u64, duration_ns: Nanos) -> Vec<[Nanos; 2]> {
    let o = &scenario.sensors.optical;
    let mut out: Vec<[Nanos; 2]> = o.occlusions.iter().map(|iv| [s_to_ns(iv.start_s), s_to_ns(iv.start_s + iv.duration_s)]).collect();
    let r = &o.random_occlusions;
    if r.per_minute > 0.0 {
        let mut rng = Rng::stream(seed, "sensors.optical.occlusions");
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
