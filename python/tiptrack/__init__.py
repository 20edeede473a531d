"""tiptrack: real-time tip tracking of surgical instruments by asynchronous multi-sensor fusion.

The engine is Rust (``tiptrack._tiptrack``); this package re-exports it and adds the command line,
file formats and reports. Time is integer nanoseconds, lengths are millimetres, transforms are
named ``AToB`` and are 4×4 numpy arrays.
"""

from tiptrack._tiptrack import (
    ConfigError,
    ConstantAcceleration,
    ConstantVelocity,
    DimensionError,
    Imm,
    InvalidInputError,
    KalmanFilter,
    LocalTrack,
    LocalTracker,
    NumericalError,
    Pinhole,
    PositionMeasurement,
    RangeBearing,
    Singer,
    TimeOrderError,
    TiptrackError,
    UnscentedKalmanFilter,
    UpdateInfo,
    __version__,
    average_chi2_band,
    chi2_quantile,
    nees,
)

__all__ = [
    "ConfigError",
    "ConstantAcceleration",
    "ConstantVelocity",
    "DimensionError",
    "Imm",
    "InvalidInputError",
    "KalmanFilter",
    "LocalTrack",
    "LocalTracker",
    "NumericalError",
    "Pinhole",
    "PositionMeasurement",
    "RangeBearing",
    "Singer",
    "TimeOrderError",
    "TiptrackError",
    "UnscentedKalmanFilter",
    "UpdateInfo",
    "__version__",
    "average_chi2_band",
    "chi2_quantile",
    "nees",
]
