//! The seam between transport and estimation. The service calls a [`Pipeline`] from one thread,
//! in one order: samples as they arrive and output requests at the scheduled output times. A
//! pipeline must be a deterministic function of that call sequence, because replay reproduces
//! live outputs bit for bit by repeating the calls. The pipeline is the one estimator
//! (tiptrack_estimator::Estimator) with the configured `method`; the trait stays so the engine
//! can be tested with a stand-in.

pub use tiptrack_estimator::{CenterRejections, ClockStatus, EmCorrectionStatus, FusedTip, Mat4, Sample, SensorStatus};
use tiptrack_estimator::{Estimator, Method};

use crate::config::ServiceConfig;
use crate::error::ServiceError;

pub trait Pipeline: Send {
    /// Short name, written into recordings and status messages.
    fn name(&self) -> &str;
    /// `t_sensor_ns` is on the sensor's clock (the OpenIGTLink timestamp), `t_arrival_ns` on the
    /// reference clock.
    fn on_sample(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample);
    /// The tip at reference time `t_ns`, or `None` when nothing current is known.
    fn output(&mut self, t_ns: i64) -> Option<FusedTip>;
    fn status(&self) -> Vec<SensorStatus>;
    /// Every sensor's clock (configured, or as found online).
    fn clocks(&self) -> Vec<ClockStatus>;
    /// Work that may wait until the outputs have gone out (see Estimator::idle).
    fn idle(&mut self) {}
    /// What the EM-correcting methods (patent, tiptrack) know: the bias at the coils.
    fn em_corrections(&self) -> Vec<EmCorrectionStatus> {
        Vec::new()
    }
    /// The motion's q in force now (mm²/s³), if the pipeline has one.
    fn motion_q_mm2_s3(&self) -> Option<f64> {
        None
    }
}

impl Pipeline for Estimator {
    fn name(&self) -> &str {
        Estimator::name(self)
    }
    fn on_sample(&mut self, sensor: usize, t_sensor_ns: i64, t_arrival_ns: i64, sample: &Sample) {
        Estimator::on_sample(self, sensor, t_sensor_ns, t_arrival_ns, sample)
    }
    fn output(&mut self, t_ns: i64) -> Option<FusedTip> {
        Estimator::output(self, t_ns)
    }
    fn status(&self) -> Vec<SensorStatus> {
        Estimator::status(self)
    }
    fn clocks(&self) -> Vec<ClockStatus> {
        Estimator::clocks(self)
    }
    fn idle(&mut self) {
        Estimator::idle(self)
    }
    fn em_corrections(&self) -> Vec<EmCorrectionStatus> {
        // Only the configured method's: the others run for evaluation, not for the stream.
        Estimator::em_corrections(self).into_iter().filter(|c| c.method == self.method().name()).collect()
    }
    fn motion_q_mm2_s3(&self) -> Option<f64> {
        Some(Estimator::motion_q_mm2_s3(self))
    }
}

/// The estimator for `config` with method `name` (a method name, or the long names older
/// recordings carry: `fused-optimal`, `interim-latest-local-track`).
pub fn by_name(name: &str, config: &ServiceConfig) -> Result<Box<dyn Pipeline>, ServiceError> {
    let mut c = config.estimator();
    c.method = Method::parse(name)?;
    Ok(Box::new(Estimator::new(&c)?))
}

/// The estimator for `config` with its configured `method`.
pub fn configured(config: &ServiceConfig) -> Result<Box<dyn Pipeline>, ServiceError> {
    Ok(Box::new(Estimator::new(&config.estimator())?))
}

/// Method names as recordings carry them: `tiptrack`, the default where there are an em and an
/// optical sensor (Method::default_for), `fused` elsewhere.
pub const TIPTRACK_NAME: &str = "tiptrack";
pub const FUSED_NAME: &str = "fused";
pub const INTERIM_NAME: &str = "interim";
