//! `ClockSource::Online` for a recording: which stream each tip sensor's clock is read against
//! (tiptrack_core::clock_estimation::live does the work, sample by sample in arrival order).
//!
//! The optical tracker's clock is the reference (without one, the first position sensor's).
//! - group 0: the EM0 coil, rigid with the marker, against the optical marker mapped to EM0's
//!   origin (the flexible tip's deflection cannot pass for a time shift). EM2 uses that clock:
//!   one tracker, one clock. Without EM0 in the recording, EM2's tip is in group 1.
//! - group 1: ultrasound and the other position sensors: their tip against the reference tip.

use tiptrack_core::clock_estimation::{LiveClocks, LiveRole, LiveSensor, OffsetFilterConfig};
use tiptrack_core::Matrix;

use crate::measurements::{TipSensor, TipSensorKind};

pub const EM0_GROUP: usize = 0;
pub const TIP_GROUP: usize = 1;

/// The live clocks of `sensors`: `reference` is the reference sensor's index, `em_via_em0`
/// whether EM0 is there; `r` a typical sample covariance per sensor; `tip_reference_r` and
/// `em0_reference_r` the reference streams' sample covariances.
pub fn build(sensors: &[TipSensor], reference: Option<usize>, em_via_em0: bool, r: &[Matrix<3, 3>], tip_reference_r: Matrix<3, 3>, em0_reference_r: Matrix<3, 3>) -> LiveClocks {
    let specs: Vec<LiveSensor> = sensors
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let em = s.kind == TipSensorKind::Em;
            let role = if Some(k) == reference {
                LiveRole::Reference { group: TIP_GROUP }
            } else if em && em_via_em0 {
                LiveRole::Online { group: EM0_GROUP, feeds: false }
            } else {
                LiveRole::Online { group: TIP_GROUP, feeds: true }
            };
            let mut filter = OffsetFilterConfig::default();
            if em {
                // Moving metal walks the bias in time; the field bends over the instrument's
                // reach (as tuned on or-hard, crates/tiptrack-eval/tests/clock_or_hard.rs).
                filter.bias_rw_mm = 0.1;
                filter.prior_gradient_sd = 0.3;
                filter.gradient_rw_per_sqrt_mm = 0.005;
            }
            LiveSensor { name: s.name.clone(), role, r: r[k], filter }
        })
        .collect();
    LiveClocks::new(&specs, &[em0_reference_r, tip_reference_r]).expect("valid settings and covariances")
}
