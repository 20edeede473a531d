"""ClockEstimator through Python: bad input raises specific errors and changes nothing; a short
synthetic stream (fixed seed) with a +80 ms EM clock gives the offset within its stated σ."""

import numpy as np
import pytest

from tiptrack import _tiptrack as tt

R_EM = np.eye(3) * 0.15**2
R_OPT = np.eye(3) * 0.07**2


def test_bad_input_raises_specific_errors() -> None:
    c = tt.ClockEstimator(["em"], R_EM, R_OPT)
    c.update("em", 1_000, np.zeros(3))
    with pytest.raises(tt.InvalidInputError):
        c.update("nope", 2_000, np.zeros(3))
    with pytest.raises(tt.InvalidInputError):
        c.update(3, 2_000, np.zeros(3))
    with pytest.raises(tt.TimeOrderError):
        c.update("em", 1_000, np.zeros(3))
    with pytest.raises(tt.InvalidInputError):
        c.update("em", 2_000, np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(tt.InvalidInputError):
        c.update("em", 2_000, np.zeros(3), R=np.diag([1.0, -1.0, 1.0]))
    with pytest.raises(tt.DimensionError):
        c.update("em", 2_000, np.zeros(2))
    with pytest.raises(tt.ConfigError):
        tt.ClockEstimator(["em"], R_EM, R_OPT, prior_offset_sd_ns=-1)
    with pytest.raises(tt.InvalidInputError):
        tt.ClockEstimator(["em"], -R_EM, R_OPT)
    c.push_reference(10, np.zeros(3))
    with pytest.raises(tt.TimeOrderError):
        c.push_reference(10, np.zeros(3))
    est = c.estimate("em")
    assert est["counts"]["pending"] == 1 and not est["converged"]
    c.update("em", 2_000, np.zeros(3))  # still works after the refusals


def test_short_synthetic_run_finds_80_ms() -> None:
    rng = np.random.default_rng(7)
    offset_ns, drift = 80_000_000, 20e-6

    def tip(t: float) -> np.ndarray:  # smooth 3-D motion, 2–6 cm/s
        return np.array([20 * np.sin(1.3 * t), 15 * np.sin(0.9 * t + 1.0) + 100, 8 * np.sin(2.1 * t) - 50])

    msgs: list[tuple[int, str, int, np.ndarray]] = []
    for k in range(int(12 * 60)):
        t = int(k * 1e9 / 60)
        msgs.append((t + 15_000_000, "opt", t, tip(t * 1e-9) + rng.normal(0, 0.07, 3)))
    for k in range(int(12 * 40)):
        t = int(k * 25e6)
        bias = np.array([1.0, -2.0, 0.5])
        msgs.append((t + 30_000_000, "em", t + offset_ns + int(drift * t), tip(t * 1e-9) + bias + rng.normal(0, 0.15, 3)))
    msgs.sort(key=lambda m: m[0])
    c = tt.ClockEstimator(["em"], R_EM, R_OPT, jitter_ns=0)
    for _, kind, stamp, z in msgs:
        if kind == "opt":
            c.push_reference(stamp, z)
        else:
            c.update("em", stamp, z)
    est = c.estimate("em")
    truth = offset_ns + drift * est["epoch_ns"]
    err = est["offset_ns"] - truth
    assert est["motion_s"] > 5.0 and est["converged"]
    assert abs(err) < 4 * est["offset_sd_ns"], (err, est)
