//! The sensors: each turns the true world at its sampling instants into the messages it would
//! send. Every sensor has its own schedule (rate, clock, latency; see `clock.rs`) and its own
//! random streams.

pub mod acoustic;
pub mod em;
pub mod force;
pub mod optical;
pub mod position;
pub mod ultrasound;

use std::borrow::Cow;

use nalgebra::Vector3;

use crate::clock::Tick;
use crate::recording::{Payload, Sample};

pub fn sample(device: impl Into<Cow<'static, str>>, sensor: impl Into<Cow<'static, str>>, tick: &Tick, payload: Payload) -> Sample {
    Sample {
        device: device.into(),
        sensor: sensor.into(),
        t_sensor_ns: tick.t_sensor_ns,
        t_arrival_ns: tick.t_arrival_ns,
        t_true_ns: tick.t_true_ns,
        payload,
    }
}

pub fn add(a: [f64; 3], v: &Vector3<f64>) -> [f64; 3] {
    [a[0] + v.x, a[1] + v.y, a[2] + v.z]
}
