//! Methods are named configurations of the one estimator (estimator.rs), never second pipelines:
//! they share the sensors' measurements, clocks and local trackers, and differ only in what the
//! output is made of.
//!
//! - `fused` (default): the fusion center's BLUE over every sensor's latest local track, exact
//!   cross-covariances (the patent's Eq. 5; fusion-math.md §1);
//! - `fused_independent`: the same tracks fused as if their errors were independent;
//! - `fused_ci`: covariance intersection;
//! - `centralized`: one filter over every raw measurement, late ones placed exactly (the
//!   reference the decentralized methods are measured against);
//! - `em_raw`: the latest EM tip as measured (registered, uncorrected), its covariance R;
//! - `optical_rigid`: the latest optical tip through the rigid model, held through an occlusion
//!   with the covariance of that sample (what a naive system claims);
//! - `interim`: the most recently updated live local track, predicted (kept for comparison).
//! - `patent`: US 2013/0030286 \[0030\]–\[0039\]: per optical frame the WLS bias (Eq. 26) of the
//!   shaft coil nearest the tip against the optical pose corrects the EM tip, then `fused`;
//! - `tiptrack`: the distortion as a spatio-temporal map learned from the shaft coil, predicted at
//!   the tip coil with its uncertainty, gated and watched for changes, then `fused`
//!   (em_correction.rs); with a `flexible` segment configured, the segment's bend as state and the
//!   optical tip through it (deflection.rs);
//! - `acoustic_only`: the acoustic sensor's own range-only local track (range_tracker.rs),
//!   predicted, with its beacons' registration error added.

use serde::{Deserialize, Serialize};

use crate::datasheet::SensorKind;
use crate::error::EstimatorError;

#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    EmRaw,
    OpticalRigid,
    #[default]
    Fused,
    FusedIndependent,
    FusedCi,
    Centralized,
    Interim,
    Patent,
    Tiptrack,
    AcousticOnly,
}

impl Method {
    /// The method a configuration that names none runs: `tiptrack` where it can (an em and an
    /// optical sensor: it learns the EM's field against the optical), else `fused`.
    pub fn default_for(kinds: impl IntoIterator<Item = SensorKind>) -> Method {
        let kinds: Vec<SensorKind> = kinds.into_iter().collect();
        if kinds.contains(&SensorKind::Em) && kinds.contains(&SensorKind::Optical) {
            Method::Tiptrack
        } else {
            Method::Fused
        }
    }

    pub const ALL: [Method; 10] = [
        Method::EmRaw,
        Method::OpticalRigid,
        Method::Fused,
        Method::FusedIndependent,
        Method::FusedCi,
        Method::Centralized,
        Method::Interim,
        Method::Patent,
        Method::Tiptrack,
        Method::AcousticOnly,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Method::EmRaw => "em_raw",
            Method::OpticalRigid => "optical_rigid",
            Method::Fused => "fused",
            Method::FusedIndependent => "fused_independent",
            Method::FusedCi => "fused_ci",
            Method::Centralized => "centralized",
            Method::Interim => "interim",
            Method::Patent => "patent",
            Method::Tiptrack => "tiptrack",
            Method::AcousticOnly => "acoustic_only",
        }
    }

    /// By name; the long names older service recordings carry are read too.
    pub fn parse(name: &str) -> Result<Method, EstimatorError> {
        match name {
            "fused-optimal" => return Ok(Method::Fused),
            "interim-latest-local-track" => return Ok(Method::Interim),
            _ => {}
        }
        Self::ALL.into_iter().find(|m| m.name() == name).ok_or_else(|| {
            EstimatorError::config("method", format!("{name:?} is not a method (known: {})", Self::ALL.map(Method::name).join(", ")))
        })
    }

    /// The fusion center's rule, for the methods that use the center.
    pub fn fusion(self) -> Option<tiptrack_core::fusion::Method> {
        use tiptrack_core::fusion::{CiCriterion, Method as F};
        match self {
            Method::Fused => Some(F::Optimal),
            Method::FusedIndependent => Some(F::Independent),
            Method::FusedCi => Some(F::CovarianceIntersection(CiCriterion::Trace)),
            _ => None,
        }
    }

    /// Whether the method corrects the EM tip by its shaft coils (then fuses as `fused`).
    pub fn corrects_em(self) -> bool {
        matches!(self, Method::Patent | Method::Tiptrack)
    }

    /// The sensor kind whose latest measurement the raw methods hold.
    pub fn raw_kind(self) -> Option<SensorKind> {
        match self {
            Method::EmRaw => Some(SensorKind::Em),
            Method::OpticalRigid => Some(SensorKind::Optical),
            _ => None,
        }
    }
}
