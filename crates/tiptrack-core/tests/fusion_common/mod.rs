//! Shared by the fusion tests: a seeded RNG and the linear-Gaussian 3-D scenario of issue 3
//! (three sensors at 60 / 40 / 20 Hz, own clocks, arrival delays 5–120 ms, FIFO per sensor).
#![allow(dead_code)]

use tiptrack_core::local_tracker::{LocalTrack, LocalTracker, LocalTrackerConfig};
use tiptrack_core::TrackerError;
use tiptrack_core::models::{ConstantVelocity, MotionModel};
use tiptrack_core::time::NS_PER_MS;
use tiptrack_core::{Clock, Matrix, Nanos, Vector};

/// SplitMix64 with Box–Muller normals: small, seeded, the same on every platform.
pub struct Rng {
    state: u64,
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self { state: seed, spare: None }
    }
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let a = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * a.sin());
        r * a.cos()
    }
    pub fn normal_vec<const N: usize>(&mut self) -> Vector<N> {
        Vector::<N>::from_fn(|_, _| self.normal())
    }
    /// A sample of N(0, P), P positive definite.
    pub fn gaussian<const N: usize>(&mut self, p: &Matrix<N, N>) -> Vector<N> {
        let l = nalgebra::Cholesky::new(*p).expect("sampling covariance is positive definite").l();
        l * self.normal_vec::<N>()
    }
    /// A random symmetric positive definite matrix.
    pub fn spd<const N: usize>(&mut self, scale: f64) -> Matrix<N, N> {
        let a = Matrix::<N, N>::from_fn(|_, _| self.normal());
        (a * a.transpose() + Matrix::<N, N>::identity() * 0.5) * scale
    }
}

pub struct SensorSpec {
    pub name: &'static str,
    pub rate_hz: f64,
    pub r: Matrix<3, 3>,
    pub clock: Clock,
}

pub struct Scenario {
    /// CV acceleration noise density (mm²/s³).
    pub q: f64,
    pub duration_ns: Nanos,
    pub sensors: Vec<SensorSpec>,
    /// Prior velocity variance ((mm/s)²), of the truth and of every tracker.
    pub v0_var: f64,
    /// Arrival delay, uniform in this range (ms), FIFO per sensor.
    pub delay_ms: (f64, f64),
    pub fusion_period_ns: Nanos,
}

/// The issue-3 scenario: optical 60 Hz, EM 40 Hz, ultrasound 20 Hz (anisotropic), own clocks.
pub fn issue3() -> Scenario {
    let diag = |a: f64, b: f64, c: f64| Matrix::<3, 3>::from_diagonal(&Vector::<3>::new(a * a, b * b, c * c));
    Scenario {
        q: 200.0,
        duration_ns: 4_000 * NS_PER_MS,
        sensors: vec![
            SensorSpec { name: "optical", rate_hz: 60.0, r: diag(0.25, 0.25, 0.25), clock: Clock::with_offset(3 * NS_PER_MS) },
            SensorSpec { name: "em", rate_hz: 40.0, r: diag(0.6, 0.6, 0.6), clock: Clock { offset_ns: -47_000_123, drift: 30e-6, epoch_ns: 0 } },
            SensorSpec { name: "us", rate_hz: 20.0, r: diag(0.3, 0.3, 1.2), clock: Clock { offset_ns: 1_234_567_891, drift: -50e-6, epoch_ns: 0 } },
        ],
        v0_var: 2500.0,
        delay_ms: (5.0, 120.0),
        fusion_period_ns: 20 * NS_PER_MS,
    }
}

#[derive(Debug, Clone, Copy)]
pub struct Event {
    pub sensor: usize,
    pub t_sensor_ns: Nanos,
    pub t_ref_ns: Nanos,
    pub z: Vector<3>,
    pub arrival_ns: Nanos,
}

pub struct Run {
    /// Events sorted by arrival (ties by sensor).
    pub events: Vec<Event>,
    /// Fusion times on the reference clock.
    pub fusion_times: Vec<Nanos>,
    times: Vec<Nanos>,
    states: Vec<Vector<6>>,
}

impl Run {
    /// True state at a time that was simulated (a measurement or fusion time).
    pub fn truth(&self, t: Nanos) -> Vector<6> {
        let i = self.times.binary_search(&t).expect("truth is simulated at every event and fusion time");
        self.states[i]
    }
}

impl Scenario {
    pub fn trackers(&self) -> Vec<LocalTracker<6>> {
        self.trackers_with(|| Box::new(ConstantVelocity::new(self.q)))
    }

    /// The trackers with a model of the caller's (each its own instance).
    pub fn trackers_with(&self, model: impl Fn() -> Box<dyn MotionModel<6>>) -> Vec<LocalTracker<6>> {
        self.sensors
            .iter()
            .map(|s| {
                let cfg = LocalTrackerConfig { sensor: s.name.into(), clock: s.clock, r: s.r, init_derivative_var: [self.v0_var, self.v0_var] };
                LocalTracker::new(cfg, model()).unwrap()
            })
            .collect()
    }

    /// One Monte Carlo run. `delays = false` gives arrival = measurement time.
    pub fn run(&self, seed: u64, delays: bool) -> Run {
        self.run_with(seed, delays, &ConstantVelocity::new(self.q))
    }

    /// One run whose truth moves as `model` says over each interval (its `_over` noise: a model
    /// with a q schedule moves the truth by the schedule).
    pub fn run_with(&self, seed: u64, delays: bool, model: &dyn MotionModel<6>) -> Run {
        let mut rng = Rng::new(seed);
        let mut evs = Vec::new();
        for (s, spec) in self.sensors.iter().enumerate() {
            let period = (1e9 / spec.rate_hz).round() as Nanos;
            // A random phase, on the sensor's own clock.
            let first_ref = 1 + (rng.uniform() * period as f64) as Nanos;
            let mut ts = spec.clock.to_sensor(first_ref);
            loop {
                let t_ref = spec.clock.to_reference(ts);
                if t_ref > self.duration_ns {
                    break;
                }
                evs.push(Event { sensor: s, t_sensor_ns: ts, t_ref_ns: t_ref, z: Vector::<3>::zeros(), arrival_ns: 0 });
                ts += period;
            }
        }
        let fusion_times: Vec<Nanos> = (1..).map(|k| k * self.fusion_period_ns).take_while(|&t| t <= self.duration_ns).collect();
        let mut times: Vec<Nanos> = evs.iter().map(|e| e.t_ref_ns).chain(fusion_times.iter().copied()).collect();
        times.push(0);
        times.sort_unstable();
        times.dedup();
        let mut states = Vec::with_capacity(times.len());
        let mut x = Vector::<6>::zeros();
        for a in 0..3 {
            x[a] = 50.0 * rng.normal();
            x[3 + a] = self.v0_var.sqrt() * rng.normal();
        }
        let mut last = 0;
        for &t in &times {
            if t > last {
                x = model.transition(t - last) * x + rng.gaussian(&model.process_noise_over(last, t));
                last = t;
            }
            states.push(x);
        }
        let run = Run { events: Vec::new(), fusion_times, times, states };
        // Delays from their own stream, so a delayed and an undelayed run share every measurement.
        let mut delay_rng = Rng::new(seed ^ 0xDE1A_5EED);
        let mut fifo = vec![Nanos::MIN; self.sensors.len()];
        for e in &mut evs {
            let spec = &self.sensors[e.sensor];
            let p = run.truth(e.t_ref_ns);
            e.z = Vector::<3>::new(p[0], p[1], p[2]) + rng.gaussian(&spec.r);
            let d = if delays { self.delay_ms.0 + (self.delay_ms.1 - self.delay_ms.0) * delay_rng.uniform() } else { 0.0 };
            e.arrival_ns = (e.t_ref_ns + (d * NS_PER_MS as f64).round() as Nanos).max(fifo[e.sensor]);
            fifo[e.sensor] = e.arrival_ns;
        }
        evs.sort_by_key(|e| (e.arrival_ns, e.sensor, e.t_ref_ns));
        Run { events: evs, ..run }
    }
}

impl Scenario {
    /// How many fusion times fall at or after `t0`.
    pub fn fusion_times_after(&self, t0: Nanos) -> usize {
        (1..).map(|k| k * self.fusion_period_ns).take_while(|&t| t <= self.duration_ns).filter(|&t| t >= t0).count()
    }
}

/// A tracker's output with its gate's refusals left out (the default gate, χ²(3) at 0.9999,
/// refuses about one true measurement in 10⁴): `None` for `Gated`, panics on any other error.
pub fn ungated(r: Result<LocalTrack<6>, TrackerError>) -> Option<LocalTrack<6>> {
    match r {
        Ok(t) => Some(t),
        Err(TrackerError::Gated { .. }) => None,
        Err(e) => panic!("{e}"),
    }
}
