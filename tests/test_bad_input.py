"""Bad input gets a specific exception naming the sensor and the value; state is untouched."""

import numpy as np
import pytest

import tiptrack as tt

R = np.eye(3) * 0.04


def _tracker():  # type: ignore[no-untyped-def]
    t = tt.LocalTracker("optical", tt.ConstantVelocity(100.0), R)
    t.update(1_000_000_000, [1.0, 2.0, 3.0])
    t.update(1_016_666_667, [1.1, 2.0, 3.0])
    return t


def _state(t):  # type: ignore[no-untyped-def]
    return t.last_time_ns, t.predict_to(2_000_000_000)[0].copy(), t.predict_to(2_000_000_000)[1].copy()


@pytest.mark.parametrize(
    "kwargs,exc,text",
    [
        (dict(t_ns=1_033_333_333, z=[np.nan, 0, 0]), tt.InvalidInputError, "NaN"),
        (dict(t_ns=1_033_333_333, z=[np.inf, 0, 0]), tt.InvalidInputError, "inf"),
        (dict(t_ns=1_033_333_333, z=[0, 0, 0], R=np.array([[1, 0.5, 0], [0, 1, 0], [0, 0, 1.0]])), tt.InvalidInputError, "not symmetric"),
        (dict(t_ns=1_033_333_333, z=[0, 0, 0], R=np.diag([1.0, -1, 1])), tt.InvalidInputError, "not positive definite"),
        (dict(t_ns=1_033_333_333, z=[0, 0]), tt.DimensionError, r"\(3,\)"),
        (dict(t_ns=1_033_333_333, z=[0, 0, 0], R=np.eye(2)), tt.DimensionError, r"\(3, 3\)"),
        (dict(t_ns=1_016_666_667, z=[0, 0, 0]), tt.TimeOrderError, "duplicate"),
        (dict(t_ns=1_000_000_000, z=[0, 0, 0]), tt.TimeOrderError, "older"),
    ],
)
def test_refused_and_untouched(kwargs, exc, text):  # type: ignore[no-untyped-def]
    t = _tracker()
    before = _state(t)
    with pytest.raises(exc, match=text) as info:
        t.update(**kwargs)
    if exc is not tt.DimensionError:
        assert "optical" in str(info.value)
    after = _state(t)
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and np.array_equal(before[2], after[2])
    assert isinstance(info.value, ValueError) and isinstance(info.value, tt.TiptrackError)


def test_batch_counts_rejections_and_keeps_going():  # type: ignore[no-untyped-def]
    t = tt.LocalTracker("em", tt.ConstantVelocity(100.0), R)
    ts = np.array([0, 25, 25, 50, 40, 75, 100], dtype=np.int64) * 1_000_000
    z = np.zeros((7, 3))
    z[5, 1] = np.nan
    out = t.run(ts, z)
    assert list(out["row"]) == [0, 1, 3, 6]
    rows = [r for r, _ in out["rejected"]]
    assert rows == [2, 4, 5]
    assert "duplicate" in out["rejected"][0][1] and "older" in out["rejected"][1][1] and "NaN" in out["rejected"][2][1]


def test_kalman_filter_refuses_bad_input_and_keeps_state():  # type: ignore[no-untyped-def]
    h = np.hstack([np.eye(3), np.zeros((3, 3))])
    kf = tt.KalmanFilter(np.zeros(6), np.eye(6), model=tt.ConstantVelocity(1.0), H=h, R=R)
    kf.predict(10_000_000)
    x, p = kf.x.copy(), kf.P.copy()
    with pytest.raises(tt.InvalidInputError, match="R is not positive definite"):
        kf.update([0.0, 0, 0], R=-np.eye(3))
    with pytest.raises(tt.InvalidInputError, match="H contains a non-finite value NaN at row 0, column 4"):
        kf.update([0.0, 0, 0], H=np.where(np.arange(18).reshape(3, 6) == 4, np.nan, h))
    with pytest.raises(tt.DimensionError, match=r"H must have shape \(3, 6\), got \(3, 5\)"):
        kf.update([0.0, 0, 0], H=np.zeros((3, 5)))
    assert np.array_equal(kf.x, x) and np.array_equal(kf.P, p)
    with pytest.raises(tt.DimensionError):
        tt.KalmanFilter(np.zeros(5), np.eye(5))
    with pytest.raises(tt.InvalidInputError, match="P"):
        tt.KalmanFilter(np.zeros(6), -np.eye(6))


def test_config_contradictions():  # type: ignore[no-untyped-def]
    with pytest.raises(tt.ConfigError, match="exactly one"):
        tt.Imm(np.zeros(6), np.eye(6), models=[tt.ConstantVelocity(1), tt.ConstantVelocity(2)], mu=[0.5, 0.5], R=R)
    with pytest.raises(tt.ConfigError, match="sum"):
        tt.Imm(np.zeros(6), np.eye(6), models=[tt.ConstantVelocity(1), tt.ConstantVelocity(2)], mu=[0.7, 0.5], R=R, sojourn_times=[1, 1])
    with pytest.raises(tt.ConfigError, match="row 0"):
        tt.Imm(np.zeros(6), np.eye(6), models=[tt.ConstantVelocity(1), tt.ConstantVelocity(2)], mu=[0.5, 0.5], R=R,
               transition=np.array([[0.9, 0.2], [0.1, 0.9]]))
    with pytest.raises(tt.DimensionError, match="6-state"):
        tt.KalmanFilter(np.zeros(9), np.eye(9), model=tt.ConstantVelocity(1.0))
    with pytest.raises(tt.ConfigError, match="clock_drift"):
        tt.LocalTracker("em", tt.ConstantVelocity(1.0), R, clock_drift=0.5)
