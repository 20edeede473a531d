//! Python bindings of the tiptrack engine: the module `tiptrack._tiptrack`.
//!
//! Thin: conversion at the boundary and dispatch to fixed-size engine types; no algorithm here.

mod bench;
mod calib;
mod clock;
mod convert;
mod errors;
mod eval;
mod fusion;
mod igtl;
mod imm;
mod kf;
mod models;
mod service;
mod sim;
mod stats;
mod study;
mod tracker;
mod ukf;
mod update;

use pyo3::prelude::*;

#[pymodule]
fn _tiptrack(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    errors::register(m)?;
    models::register(m)?;
    stats::register(m)?;
    bench::register(m)?;
    service::register(m)?;
    fusion::register(m)?;
    calib::register(m)?;
    clock::register(m)?;
    sim::register(m)?;
    eval::register(m)?;
    study::register(m)?;
    m.add_class::<kf::KalmanFilter>()?;
    m.add_class::<ukf::UnscentedKalmanFilter>()?;
    m.add_class::<imm::Imm>()?;
    m.add_class::<tracker::LocalTracker>()?;
    m.add_class::<tracker::LocalTrack>()?;
    m.add_class::<update::UpdateInfo>()?;
    m.add_class::<igtl::IgtlStream>()?;
    Ok(())
}
