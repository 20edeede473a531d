"""tiptrack: real-time tip tracking of surgical instruments by asynchronous multi-sensor fusion.

The engine is Rust (``tiptrack._tiptrack``); this package re-exports it and adds the command line,
file formats and reports. Time is integer nanoseconds, lengths are millimetres, transforms are
named ``AToB`` and are 4×4 numpy arrays.
"""

import numpy as np
import numpy.typing as npt

from tiptrack._tiptrack import (
    CentralizedFilter,
    ConfigError,
    ConstantAcceleration,
    ConstantVelocity,
    DimensionError,
    FusedTrack,
    FusionCenter,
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
    batch_nees_test,
    chi2_quantile,
    nees,
)
from tiptrack._tiptrack import (  # calibration
    CalibrationError,
    Dwell,
    HandEyeResult,
    Jitter,
    PivotResult,
    PositionHandEyeResult,
    RefinedOffset,
    Registration,
    TemporalResult,
    detect_dwells,
    detect_pivot_dwells,
    hand_eye,
    hand_eye_position_only,
    pivot_calibration,
    pose_jitter,
    register_points,
    temporal_calibration,
    temporal_refine,
)


def rigid_inverse(t: npt.ArrayLike, *, atol: float = 1e-3) -> npt.NDArray[np.float64]:
    """The inverse of a rigid transform ``AToB`` (4×4, or a stack (n, 4, 4)): ``BToA`` = [R' −R't].

    Tracker matrices are a little off SO(3) (PLUS files by up to 5e-4); their general inverse
    carries that error into every point, the rigid one does not. Refused with ``DimensionError``
    when not (4, 4) / (n, 4, 4), and with ``InvalidInputError`` naming what is wrong when not
    finite, when the bottom row is not [0, 0, 0, 1], when R'R differs from I by more than
    ``atol`` (a scale or shear: wrong units?) or when det R < 0 (a reflection).
    """
    m = np.asarray(t, dtype=float)
    if m.shape[-2:] != (4, 4) or m.ndim not in (2, 3):
        raise DimensionError(f"rigid_inverse: expected a 4×4 matrix or an (n, 4, 4) stack, got shape {m.shape}")
    stack = m.reshape(-1, 4, 4)
    for k, a in enumerate(stack):
        at = f"T[{k}]" if m.ndim == 3 else "T"
        if not np.isfinite(a).all():
            raise InvalidInputError(f"rigid_inverse: {at} is not finite")
        if not np.array_equal(a[3], [0.0, 0.0, 0.0, 1.0]):
            raise InvalidInputError(f"rigid_inverse: {at} has bottom row {a[3].tolist()}, not [0, 0, 0, 1]")
        r = a[:3, :3]
        err = float(np.abs(r.T @ r - np.eye(3)).max())
        if err > atol:
            raise InvalidInputError(f"rigid_inverse: {at}'s rotation is not orthonormal (|R'R − I| = {err:.2e} > {atol:g}): "
                                    "a scale or shear, wrong units?")
        if np.linalg.det(r) < 0:
            raise InvalidInputError(f"rigid_inverse: {at}'s rotation has det {np.linalg.det(r):.3f}: a reflection, not a rotation")
    rt = np.transpose(stack[:, :3, :3], (0, 2, 1))
    inv = np.repeat(np.eye(4)[None], stack.shape[0], axis=0)
    inv[:, :3, :3] = rt
    inv[:, :3, 3] = -np.einsum("nij,nj->ni", rt, stack[:, :3, 3])
    return inv.reshape(m.shape)


__all__ = [
    "CentralizedFilter",
    "ConfigError",
    "ConstantAcceleration",
    "ConstantVelocity",
    "DimensionError",
    "FusedTrack",
    "FusionCenter",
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
    "batch_nees_test",
    "chi2_quantile",
    "nees",
    # calibration
    "CalibrationError",
    "Dwell",
    "HandEyeResult",
    "PivotResult",
    "PositionHandEyeResult",
    "Registration",
    "RefinedOffset",
    "TemporalResult",
    "Jitter",
    "detect_dwells",
    "detect_pivot_dwells",
    "hand_eye",
    "hand_eye_position_only",
    "pivot_calibration",
    "register_points",
    "temporal_calibration",
    "temporal_refine",
    "pose_jitter",
    "rigid_inverse",
]
